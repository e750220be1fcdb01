# score: PDMS v1.1 / EPDMS v2 / SDR for every candidate and the human GT (values equal ScoreConfig defaults)
sdr_variant: pdms            # pdms = the released reward (gate NC, DAC; EP, TTC, HC; gamma 0.6/0.6/1) | epdms = the paper's
human_penalty_filter: true   # EPDMS: NAVSIM HEAD human penalty filter (ScorerConfig.human_penalty_filter)
scene_cache: true            # write score/cache/<hash>.npz per scene (scorer structures) for fte serve-scorer --run
