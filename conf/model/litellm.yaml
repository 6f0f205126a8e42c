# Any litellm model: model.name=<provider/model>, and model.api_base= for a local server.
defaults:
  - litellm_schema
  - _self_
id: litellm
name: ???
