# train-planner: diffusion planner training (values equal TrainPlannerConfig defaults).
# Demo size: trains in about 2-3 minutes on 2 CPU cores. Scale up for navtrain on a GPU with e.g.
#   fte train-planner --device cuda --epochs 200 --max-minutes 600 --batch-size 512 --d-model 256 --num-layers 6
epochs: 60                          # training epochs over the (augmented) training scenes
max_minutes: 0.0                    # optional wall-clock bound in minutes, 0 = none (a bound makes the result depend on machine speed)
batch_size: 64                      # training batch size (scenes)
lr: 0.001                           # AdamW peak learning rate (linear warmup, cosine decay)
weight_decay: 0.05                  # AdamW weight decay
warmup_steps: 100                   # linear learning-rate warmup steps
val_fraction: 0.2                   # share of logs held out for validation (at least one log when there are two or more)
mirror: true                        # add each training scene mirrored about the ego x axis (left <-> right command)
agent_dropout: 0.3                  # probability of hiding each agent token in a training example
command_dropout: 0.1                # probability of replacing a training example's command by 'unknown'
keep_best: true                     # keep the weights of the epoch with the lowest validation loss (early stopping)
noisings: 4                         # (timestep, noise) draws per scene per step; one scene encoding serves them all
normalization: navsim               # trajectory box: 'navsim' (ReCogDrive's fixed NAVSIM box) or 'fit' (training data + 10 percent margin)
d_model: 128                        # token width
num_heads: 4                        # attention heads
num_layers: 3                       # denoiser blocks (self-attention + cross-attention + MLP)
scene_layers: 1                     # transformer layers over the scene tokens
ffn_mult: 2                         # MLP hidden width / d_model
num_agents: 16                      # nearest agents encoded as tokens
num_lanes: 32                       # nearest lane-centerline pieces encoded as tokens
lane_points: 10                     # points per lane piece
lane_piece_length: 20.0             # arc length of a lane piece, metres
radius: 60.0                        # agents and lanes farther than this from the ego are ignored, metres
train_stride_s: 0.1                 # re-cut training windows from the ingest stage's sources at this stride, seconds (0: train on the run's ingest scenes as they are)
threads: 0                          # torch CPU threads (0: torch's default; 1 is faster on a machine busy with other work)
