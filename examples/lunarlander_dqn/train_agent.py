"""Train the value-based LunarLander-v3 example: stable-baselines3 DQN, saved as `agent.zip` beside this file.

    python examples/lunarlander_dqn/train_agent.py      # 300k steps, about 15-25 minutes on 2 CPU cores

The training loop is the LunarLander example's (RL Baselines3 Zoo hyperparameters, the best greedy checkpoint on 30
seeded episodes kept, an agent below 200 refused); this script only runs it with the DQN settings.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    defaults = ["--algo", "dqn", "--steps", "300000", "--every", "25000", "--out", str(HERE / "agent.zip")]
    sys.argv = [sys.argv[0], *defaults, *sys.argv[1:]]  # later flags override these
    runpy.run_path(str(HERE.parent / "lunarlander" / "train_agent.py"), run_name="__main__")
