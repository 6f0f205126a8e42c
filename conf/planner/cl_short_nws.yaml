# CL-S-NWS: as CL-S, replanning from scratch (no previous plan).
id: cl_short_nws
kind: closed_loop
horizon: short
warm_start: false
