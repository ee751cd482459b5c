"""Off-policy RL: DDPG, DQN and the replay buffer."""
