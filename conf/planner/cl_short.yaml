# CL-S: replan after 2 actions (budget k), warm-started.
id: cl_short
kind: closed_loop
horizon: short
warm_start: true
