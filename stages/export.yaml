# export: SFT (LLaMA-Factory), RL (EasyR1 / verl), stats.json and the dataset card (values equal ExportConfig defaults)
test_fraction: 0.05       # share of scene tokens in the RL test split (smallest sha256(token) first)
test_tokens_file: ""      # one RL test token per line (tab-separated extras ignored); overrides test_fraction; part of the task key
verl: false               # also write rl/verl/
image_policy: auto        # camera (camera only) | bev (BEV raster everywhere) | any (camera, else BEV) | auto (camera for logs with a front camera, else any)
image_path_prefix: ""     # provenance path prefix of embedded images, e.g. navsim/
dataset_name: fte_sft     # LLaMA-Factory dataset name in dataset_info.json
data_source: fte_navsim   # verl data_source
rescore_metric: released_pdms  # re-score each answer as the reward reads it: released_pdms | sdr | pdms | epdms | none
rescore_min: 0.95         # keep an expansion only if its answer's re-score is > this
