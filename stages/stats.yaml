# stats: step-wise normalization statistics (values equal StatsConfig defaults)
source: computed            # computed | navtrain (the released stats, for released checkpoints)
trajectories: gt             # gt (the released practice: human GT futures) | gt+expansions
ddof: 0
min_std: 0.001
min_points: 1000             # computed: refuse fewer trajectories than this (the sample has 91: use navtrain or allow_few_points)
allow_few_points: false      # computed: accept fewer than min_points anyway
