# pwconvert manifest for the bundled stable-baselines3 SAC Pendulum-v1 agent (examples/pendulum/agent.zip).
# One continuous action (torque in [-2, 2]); as in the paper's Bipedal Walker set-up, a +1 and a -1 prototype chosen
# as the collected states where the black box pushes hardest each way (ideal), with tanh: SAC squashes with tanh
# and unscales, and the wrapper learns the action before the unscaling.
pwconvert: 1
name: pendulum
agent:
  format: sb3
  head: actor.mu
env:
  id: Pendulum-v1
  observation_labels: [cos angle, sin angle, angular velocity]
data:
  episodes: 30
  seed: 0
actions:
  - name: torque
    activation: tanh
    prototypes:
      - {name: full torque anticlockwise, weight: 1.0, state: {ideal: [2.0]}}
      - {name: full torque clockwise, weight: -1.0, state: {ideal: [-2.0]}}
training:
  prototype_size: 50
  seed: 0
evaluation:
  episodes: 30
