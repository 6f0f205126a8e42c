# A privileged scripted planner: reads the rules and the scene, answers in the model's JSON.
id: oracle
_target_: vlmplan.models.oracle.OracleModel
