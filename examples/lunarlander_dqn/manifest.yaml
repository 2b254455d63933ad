# pwconvert manifest for the bundled stable-baselines3 DQN LunarLander-v3 agent (examples/lunarlander_dqn/agent.zip).
# A value-based agent: its four Q-values are often near-tied, so the wrapper's fidelity is reported both as exact
# agreement and as the share of states where the black box values the wrapper's action within 1% of its best.
# Four prototypes per action, as `pwconvert init` writes for a value-based agent: the heads need that room to
# follow its choices. `select: confident` picks typical states where the agent is sure, away from other actions'
# prototypes; manifest_paper.yaml is the paper's setup (one `class_mean` prototype per action).
pwconvert: 1
name: lunarlander-dqn
agent:
  format: sb3
  head: q_net.q_net.4     # DQN's last Q layer; its input, the 256-d output of the second hidden layer, is the latent
env:
  id: LunarLander-v3
  observation_labels: [x, y, x velocity, y velocity, angle, angular velocity, left leg down, right leg down]
data:
  episodes: 30
  seed: 0
actions:
  - name: do nothing
    prototypes:
      - {name: typical 'do nothing' state, weight: 1.0, state: {select: confident}}
      - {name: typical 'do nothing' state 2, weight: 1.0, state: {select: confident}}
      - {name: typical 'do nothing' state 3, weight: 1.0, state: {select: confident}}
      - {name: typical 'do nothing' state 4, weight: 1.0, state: {select: confident}}
  - name: fire left engine
    prototypes:
      - {name: typical 'fire left engine' state, weight: 1.0, state: {select: confident}}
      - {name: typical 'fire left engine' state 2, weight: 1.0, state: {select: confident}}
      - {name: typical 'fire left engine' state 3, weight: 1.0, state: {select: confident}}
      - {name: typical 'fire left engine' state 4, weight: 1.0, state: {select: confident}}
  - name: fire main engine
    prototypes:
      - {name: typical 'fire main engine' state, weight: 1.0, state: {select: confident}}
      - {name: typical 'fire main engine' state 2, weight: 1.0, state: {select: confident}}
      - {name: typical 'fire main engine' state 3, weight: 1.0, state: {select: confident}}
      - {name: typical 'fire main engine' state 4, weight: 1.0, state: {select: confident}}
  - name: fire right engine
    prototypes:
      - {name: typical 'fire right engine' state, weight: 1.0, state: {select: confident}}
      - {name: typical 'fire right engine' state 2, weight: 1.0, state: {select: confident}}
      - {name: typical 'fire right engine' state 3, weight: 1.0, state: {select: confident}}
      - {name: typical 'fire right engine' state 4, weight: 1.0, state: {select: confident}}
training:
  prototype_size: 50
  seed: 0
evaluation:
  episodes: 30
