# A privileged scripted planner: reads the rules and the scene, answers in the model's JSON.
defaults:
  - oracle_schema
  - _self_
id: oracle
