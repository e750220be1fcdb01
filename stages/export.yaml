# export: SFT (LLaMA-Factory), RL (EasyR1 / verl), stats.json and the dataset card (values equal ExportConfig defaults)
test_fraction: 0.05       # share of scene tokens in the RL test split (smallest sha256(token) first)
test_tokens_file: ""      # one RL test token per line (tab-separated extras ignored); overrides test_fraction; part of the task key
verl: false               # also write rl/verl/
bev_fallback: true        # render a BEV image for scenes without a camera (else skip them as failures)
image_path_prefix: ""     # provenance path prefix of embedded images, e.g. navsim/
dataset_name: fte_sft     # LLaMA-Factory dataset name in dataset_info.json
data_source: fte_navsim   # verl data_source
