defaults:
  - litellm_schema
  - _self_
id: gpt-4.1-mini
name: openai/gpt-4.1-mini
api_key_env: OPENAI_API_KEY
