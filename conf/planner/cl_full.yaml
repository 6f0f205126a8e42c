# CL-F: replan after k actions (budget 2), warm-started.
id: cl_full
kind: closed_loop
horizon: full
warm_start: true
