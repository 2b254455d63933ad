# pwconvert manifest for the bundled CartPole-v1 agent (examples/cartpole/agent.pt).
# Each action gets one human-named prototype: the real state nearest the mean latent of the states in which
# the black box chose that action (the paper's choice for CartPole).
pwconvert: 1
name: cartpole
agent:
  format: auto
  head: head            # the final nn.Linear of CartPoleActor (see train_agent.py)
env:
  id: CartPole-v1
  observation_labels: [cart position, cart velocity, pole angle, pole angular velocity]
data:
  episodes: 30
  seed: 0
actions:
  - name: push left
    prototypes:
      - name: pole swinging left
        weight: 1.0
        state: {select: class_mean}
  - name: push right
    prototypes:
      - name: pole swinging right
        weight: 1.0
        state: {select: class_mean}
training:
  prototype_size: 16      # the reference code's size for CartPole
  seed: 0
evaluation:
  episodes: 30
