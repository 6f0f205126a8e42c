# Answer each query from a recorded scenario run's responses, in order: model.source=<run id>.
id: replay
_target_: vlmplan.models.replay.ReplayModel
source: ???
