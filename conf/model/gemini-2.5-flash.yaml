id: gemini-2.5-flash
_target_: vlmplan.models.llm.LiteLLMModel
name: gemini/gemini-2.5-flash
api_key_env: GEMINI_API_KEY
