# CL-H-NWS: as CL-H, replanning from scratch (no previous plan).
id: cl_half_nws
kind: closed_loop
horizon: half
warm_start: false
