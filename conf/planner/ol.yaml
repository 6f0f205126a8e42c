# OL: one plan from the open-loop prompt, executed until it ends or an action fails.
id: ol
kind: open_loop
horizon: full
warm_start: false
