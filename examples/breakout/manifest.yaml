# pwconvert manifest for the bundled Atari Breakout agent (examples/breakout/agent.pt, a CNN on 4 stacked 84x84
# grey frames; see train_agent.py). One prototype per action: the collected state nearest the mean latent of the
# states where the black box chose that action; W' is the identity. The names say what each chosen state shows
# (the bundle's sheet.png).
pwconvert: 1
name: breakout
agent:
  format: torchscript
env:
  id: ALE/Breakout-v5
  # AtariPreprocessing skips frames itself; no sticky actions (deterministic, as in the paper); a game ends after
  # 12,000 frames (3,000 agent steps; the player's best games take ~1,700): the CNN sometimes fails to serve and
  # would otherwise wait out ALE's own limit of 108,000 frames
  kwargs: {frameskip: 1, repeat_action_probability: 0.0, max_episode_steps: 12000}
  wrappers:
    - {name: AtariPreprocessing, kwargs: {}}                 # 84x84 grey, frame skip 4, up to 30 no-ops at reset
    - {name: FrameStackObservation, kwargs: {stack_size: 4}}
data:
  episodes: 24
  seed: 0
actions:
  - name: NOOP
    prototypes:
      - {name: paddle under the falling ball, weight: 1.0, state: {select: class_mean}}
  - name: FIRE
    prototypes:
      - {name: "no ball in play, serve", weight: 1.0, state: {select: class_mean}}
  - name: RIGHT
    prototypes:
      - {name: ball will land right of the paddle, weight: 1.0, state: {select: class_mean}}
  - name: LEFT
    prototypes:
      - {name: ball will land left of the paddle, weight: 1.0, state: {select: class_mean}}
training:
  # 32, not the paper's usual 50: at batch 1 the heads' cost is mostly reading their first layer's weights
  # (latent x prototypes x size), and 32 keeps the bundle within 1.25x of the CNN alone (benchmarks/PIXELS.md)
  prototype_size: 32
  dagger_episodes: 4      # pixel episodes are slow to step; the held-out fit is already near-perfect here
  seed: 0
evaluation:
  episodes: 30
