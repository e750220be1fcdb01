# select: safety threshold + greedy geometric diversity (values equal SelectConfig defaults)
score: pdms                    # score column for the safety filter: pdms (v1.1) or epdms (v2)
min_score: 0.95                # keep a candidate only if score > this (0-1 scale; the paper's "PDMS > 95")
require_not_below_human: true  # also require score >= human GT score - human_tolerance
human_tolerance: 0.0
distance: ade                  # ade | fde | max, metres over the xy of the 8 poses
margin: 1.0                    # metres; within-margin candidates of the GT or a kept one are pruned
tie_break: lateral_acc         # equal-score order in the greedy pass: candidate_id, or lateral_acc (smoother first: RMS lateral acceleration, then candidate_id)
max_per_scene: 0               # 0 = no cap
max_lateral_acc: 4.89           # m/s^2; drop a passing candidate whose peak |lateral acceleration| over its 8 waypoint steps exceeds this (NAVSIM's comfort bound; 0 = off)
intent_geometry: true          # drop candidates whose 4 s end pose shows neither their intent nor (intra) the human GT's maneuver
