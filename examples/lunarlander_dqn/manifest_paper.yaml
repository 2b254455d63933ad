# pwconvert manifest for the bundled stable-baselines3 DQN LunarLander-v3 agent (examples/lunarlander_dqn/agent.zip),
# in the paper's setup: one prototype per action, the real state nearest the mean latent of the states where the
# agent chose it. The benchmarks that compare pwconvert's training with the paper authors' loop use it
# (bench_fidelity, bench_schedules, bench_prototypes); manifest.yaml is the example's own, with four per action.
pwconvert: 1
name: lunarlander-dqn-paper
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
      - {name: typical 'do nothing' state, weight: 1.0, state: {select: class_mean}}
  - name: fire left engine
    prototypes:
      - {name: typical 'fire left engine' state, weight: 1.0, state: {select: class_mean}}
  - name: fire main engine
    prototypes:
      - {name: typical 'fire main engine' state, weight: 1.0, state: {select: class_mean}}
  - name: fire right engine
    prototypes:
      - {name: typical 'fire right engine' state, weight: 1.0, state: {select: class_mean}}
training:
  prototype_size: 50
  seed: 0
evaluation:
  episodes: 30
