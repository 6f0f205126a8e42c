# CL-H: replan after k/2 actions (budget 4), warm-started.
id: cl_half
kind: closed_loop
horizon: half
warm_start: true
