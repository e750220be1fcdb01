# stats: step-wise normalization statistics (values equal StatsConfig defaults)
source: computed            # computed | navtrain (the released stats, for released checkpoints)
trajectories: gt             # gt (the released practice: human GT futures) | gt+expansions
ddof: 0
min_std: 0.001
