# Closed-loop evaluation (eyels.closed_loop.EvalConfig).
num_targets: 50       # episodes 0..num_targets-1, scene k from episode_rng(seed, k)
seed: 0
max_steps: 1500       # fixed step budget (≈ 3× the paper's longest Fig. 8 trajectory); never raise it to hide stalls
n_jobs: 1             # worker processes (results do not depend on it)
benchmark: false
episode: null         # run only this episode
scenes_file: null     # rerun scenes recorded in an episodes.jsonl (Scene.from_dict)
chunk_size: 16        # episodes per worker task
plots: true           # fig7_altitude.png, fig8_depth.png
gif: true             # episode.gif
gif_episode: null     # default: the first successful floating episode
gif_max_frames: 60
gif_fps: 8.0
gif_size: 320          # GIF frames are downscaled to this side (px)
progress: true
resume: true          # keep finished episodes in out_dir/resume/<run key>/; a rerun (killed, or more targets) runs only the rest
