# cot: four-stage chain of thought per selected sample (values equal CotConfig defaults)
backend: rules            # rules (model-free, from the scene) | openai | transformers
backend_options: {}       # keyword options of the VLM backend, e.g. {model: Qwen/Qwen2.5-VL-72B-Instruct, base_url: http://localhost:8000/v1}
wording_seed: 0           # seeds the explanation wording (with each sample id) and teacher sampling
max_attempts: 3           # teacher requests per sample before it counts as failed
max_tokens: 1024          # teacher answer length limit, tokens
temperature: 0.0          # teacher sampling temperature (0 = greedy)
fallback_to_rules: true   # failed teacher sample -> rules answer with backend "rules-fallback" (the failure is recorded)
