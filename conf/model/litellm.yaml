# Any litellm model: model.name=<provider/model>, and model.api_base= for a local server.
id: litellm
_target_: vlmplan.models.llm.LiteLLMModel
name: ???
