id: gpt-4.1-mini
_target_: vlmplan.models.llm.LiteLLMModel
name: openai/gpt-4.1-mini
api_key_env: OPENAI_API_KEY
