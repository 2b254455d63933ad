# pwconvert manifest for the bundled stable-baselines3 PPO LunarLander-v3 agent (examples/lunarlander/agent.zip).
# One prototype per action: the real state nearest the mean latent of the states in which the black box chose
# that action (the paper's reference code does the same for its discrete domains). The names say what each
# chosen state shows (see the bundle's prototypes/ pictures); rename them as you read your agent.
pwconvert: 1
name: lunarlander
agent:
  format: sb3
  head: action_net        # PPO's action head; its input, the policy network's 64-d output, is the latent
env:
  id: LunarLander-v3
  observation_labels: [x, y, x velocity, y velocity, angle, angular velocity, left leg down, right leg down]
data:
  episodes: 30
  seed: 0
actions:
  - name: do nothing
    prototypes:
      - {name: landed on both legs, weight: 1.0, state: {select: class_mean}}
  - name: fire left engine
    prototypes:
      - {name: descending and turning clockwise, weight: 1.0, state: {select: class_mean}}
  - name: fire main engine
    prototypes:
      - {name: descending fast, weight: 1.0, state: {select: class_mean}}
  - name: fire right engine
    prototypes:
      - {name: descending left of the pad, weight: 1.0, state: {select: class_mean}}
training:
  prototype_size: 50
  seed: 0
evaluation:
  episodes: 30
