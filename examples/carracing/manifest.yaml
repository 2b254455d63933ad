# pwconvert manifest for the bundled CarRacing-v3 agent (examples/carracing/agent.pt, a CNN on the raw 96x96 RGB
# frame; see train_agent.py). The paper's four concepts (its appendix A.1): steering is the sum of a "turn left"
# (weight -1) and a "turn right" (weight +1) prototype through tanh; gas and brake have one prototype each through
# ReLU. Each prototype is the collected state whose black-box action is nearest the ideal one: full left, full
# right, full gas (on a straight), full brake (coming into a corner). Look at the bundle's sheet.png.
pwconvert: 1
name: carracing
agent:
  format: torchscript
env:
  id: CarRacing-v3
data:
  episodes: 20
  seed: 0
actions:
  - name: steering
    activation: tanh
    prototypes:
      - {name: turn left, weight: -1.0, state: {ideal: [-1.0, 0.0, 0.0]}}
      - {name: turn right, weight: 1.0, state: {ideal: [1.0, 0.0, 0.0]}}
  - name: gas
    activation: relu
    prototypes:
      - {name: accelerate on a straight, weight: 1.0, state: {ideal: [0.0, 1.0, 0.0]}}
  - name: brake
    activation: relu
    prototypes:
      - {name: brake into a turn, weight: 1.0, state: {ideal: [0.0, 0.0, 1.0]}}
training:
  # 32, not the paper's usual 50: at batch 1 the heads' cost is mostly reading their first layer's weights
  # (latent x prototypes x size), and 32 keeps the bundle within 1.25x of the CNN alone (benchmarks/PIXELS.md)
  prototype_size: 32
  dagger_episodes: 4      # pixel episodes are slow to step; the held-out fit is already near-perfect here
  seed: 0
evaluation:
  episodes: 30
