defaults:
  - litellm_schema
  - _self_
id: gemini-2.5-flash
name: gemini/gemini-2.5-flash
api_key_env: GEMINI_API_KEY
# Gemini 2.5 thinks before it answers, and its thinking counts against max_tokens: a fixed
# thinking budget leaves 4096 tokens for the plan itself (docs/protocol.md, "Models").
max_tokens: 8192
thinking_budget: 4096
