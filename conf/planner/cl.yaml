# The general closed-loop planner: set planner.horizon (full|half|short|N) and warm_start.
id: cl
kind: closed_loop
horizon: short
warm_start: true
