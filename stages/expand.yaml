# expand: intra-/inter-intent candidate sampling (values equal ExpandConfig defaults).
# navtrain scale: --noise-scales 1.0 1.5 2.0 --workers N (or --executor ray) and --device cuda
planner: ''                         # 'module:Class' of another planner (see planner/interface.py); empty: our diffusion planner
checkpoint: ''                      # planner checkpoint; empty: <run>/train-planner/planner.pt
k: 32                               # intra-intent samples per scene (scene's own command)
k_inter: 32                         # inter-intent samples per alternative intent of a challenging scene
noise_scales: [1.0, 1.5]            # noise-std multipliers; every scale is sampled
num_steps: 5                        # DDIM steps (leading spacing over T=100)
eta: 1.0                            # DDIM eta (1.0 as in ReCogDrive)
noise_clip: 1.0                     # clamp each injected standard normal draw to +-this before scaling (0: no clamp)
min_std: 0.0001                     # floor of the per-step noise std before the noise scale
scale_initial_noise: true           # also scale the initial latent (noise_scale 0 then gives one deterministic sample)
inter_intents: [straight, left, right, unknown]  # intents tried in challenging scenes
challenging_tokens_file: ''         # text file of challenging scene tokens (one a line), used with or instead of the filter stage
batch_groups: 32                    # (scene, intent) groups per planner call
precision: fp32                     # network precision of our planner: fp32, or bf16 (autocast; ~1.7x faster on CPUs with AVX512-BF16, poses differ by decimetres)
threads: 0                          # torch CPU threads (0: torch's default; 1 is faster on a machine busy with other work)
sampler: search                     # search (route-anchored truncated diffusion, scorer in the loop) or ddim (the paper's sampler)
search_round_sizes: [32, 32, 48, 48, 48, 48]  # search: samples per (scene, intent) in each round, truncated to the group's share of search_scene_budget
search_noise_scales: [1.2, 1.2, 1.0, 1.0, 1.0, 1.0]  # search: noise scale of each round (non-increasing)
search_start_steps: [4, 4, 4, 4, 4, 4]  # search: DDIM step index each round noises its anchors / parents to (of 5: 2 t=40, 3 t=20, 4 t=0)
search_scene_budget: 256            # search: most scorer calls per scene, split evenly over its (scene, intent) groups
search_smooth_basis: 3              # search: re-noising noise as polynomials of degree 1..3 in time (0 at t0); 0: white per waypoint
search_speed_range: [0.9, 1.3]      # search: rounds > 0 retime each parent along its path by a speed scale in [lo, hi]
search_perturb_lateral: 1.5         # search: rounds > 0 shift each parent sideways by up to +- this at 4 s, m (quintic ease-in: zero lateral speed / acceleration at t0, peak lateral acceleration 0.36 x shift m/s^2)
search_perturb_shrink: 0.8          # search: round r > 0 scales both ranges' distance from no change by this ** (r - 1) (shrinking mutations: later children drift less)
search_lateral_acc: 2.5             # search: cap each parent's speed scale so its peak lateral acceleration stays within this, m/s^2 (0: no cap; NAVSIM comfort allows 4.89)
search_smooth_residual: true        # search: keep only the smooth part (search_smooth_basis polynomials in time, 0 at t0) of the planner step's change
search_keep_speed: true             # search: move each denoised sample along its path back to its anchor's / parent's distance travelled by every waypoint (the planner step slowed them)
search_max_lateral_acc: 4.89        # search: a sample becomes a parent only if its peak |lateral acceleration| over its 8 waypoint steps is within this, m/s^2 (the select bar; 0: none)
search_residual_scale: 1.0          # search: keep this fraction of the planner step's change to each anchor / parent (after search_smooth_residual), 0..1
search_along_path: []               # search (default none: every sample takes the planner step): anchor path kinds (pdm, route, human, left-lane, right-lane) whose samples and descendants take the planner step only along their parent's path (no lateral bending); perturbations still retime and shift them
search_project: true                # search: replace every denoised sample by the scorer's LQR tracker + bicycle rollout of it
search_pass_bar: 0.95               # search: parents pass PDMS > this and >= the human's; none after a widening round: the group stops
anchor_offsets: [-0.5, 0.0, 0.5]    # search: lateral offsets of the route-centerline anchor paths, m (left positive)
anchor_speed_fractions: [0.2, 0.4, 0.6, 0.8, 1.0]  # search: anchor target speeds, fractions of the speed limit (fallback 15 m/s)
anchor_human_scales: [0.8, 1.0, 1.2]  # search: anchor speed profiles, scaled copies of the human's
anchor_min_travel: 0.9              # search: drop anchors (PDM-Closed's too) travelling in 4 s under this x PDM-Closed's EP reference (they cannot pass EP); 0: keep all
anchor_human_path: true             # search: also anchor on the human GT's own path (its line through the lane) x every speed profile
anchor_blend_s: 6.0                 # search: the ego's lateral offset from an anchor path fades out over this many seconds (smoothstep)
anchor_max_lateral_acc: 0.0         # search: drop anchors whose peak lateral acceleration exceeds this, m/s^2 (where any remains); 0: keep all
