# Served by DeepInfra (OpenAI-compatible, vision). Another provider: change `name` and the key.
defaults:
  - litellm_schema
  - _self_
id: llama-4-maverick
name: deepinfra/meta-llama/Llama-4-Maverick-17B-128E-Instruct-FP8
api_key_env: DEEPINFRA_API_KEY
