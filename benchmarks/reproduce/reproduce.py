"""Regenerate the paper's comparison tables with the example agents (trained by examples/*/train_agent.py).

    python benchmarks/reproduce/reproduce.py                      # all three domains, 5 runs x 30 episodes
    python benchmarks/reproduce/reproduce.py --domains cartpole --runs 2

Each domain's table is `pwconvert compare AGENT MANIFEST --runs 5 --episodes 30` and lands in results/ as JSON
(every run's numbers) and Markdown; TABLES.md puts them beside the paper's. Bipedal Walker is replaced by
Pendulum-v1: a competent Bipedal Walker agent needs about a million steps, many hours on these 2 cores.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
EXAMPLES = HERE.parents[1] / "examples"
DOMAINS = {
    "cartpole": ("agent.pt", "CartPole-v1 (the paper: Table 4, DQN black box, 200-step episodes)"),
    "lunarlander": ("agent.zip", "LunarLander-v3 (the paper: Table 2, LunarLander-v2)"),
    "pendulum": ("agent.zip", "Pendulum-v1 (continuous control, in place of the paper's Bipedal Walker: the paper columns are Bipedal Walker's, Table 1)"),
}
# The paper's numbers: method -> (reward, reward SE, fidelity, fidelity SE); accuracy in %, or MSE.
PAPER = {
    "cartpole": {"Black box": (200.0, 0.0, None, None), "PW-Net": (200.0, 0.0, 98.69, 0.001), "PW-Net*": (197.4, 1.40, 98.69, 0.0),
                 "k-means": (20.11, 9.68, 14.40, 7.77), "VIPER": (200.0, 0.0, 54.35, 3.03)},
    "lunarlander": {"Black box": (212.94, 2.63, None, None), "PW-Net": (216.94, 16.92, 97.63, 0.0), "PW-Net*": (124.54, 120.53, 88.67, 0.01),
                    "k-means": (-419.46, 119.08, 10.10, 5.87), "VIPER": (-408.81, 60.98, 59.26, 1.01), "PW-Net, random prototypes": (213.78, 11.19, None, None)},
    "pendulum": {"Black box": (310.71, 1.47, None, None), "PW-Net": (304.77, 6.72, 0.65, 0.38), "PW-Net*": (190.41, 59.51, 69.77, 15.16),
                 "k-means": (-107.72, 0.13, 136.90, 0.72), "VIPER": (-89.71, 7.51, 101.15, 8.16), "PW-Net, random prototypes": (309.44, 1.79, None, None)},
}


def run(domain: str, runs: int, episodes: int) -> dict:
    from pwconvert.baselines.compare import compare, markdown_table

    agent, _ = DOMAINS[domain]
    started = time.perf_counter()
    result = compare(EXAMPLES / domain / agent, EXAMPLES / domain / "manifest.yaml", runs=runs, episodes=episodes)
    result["seconds"] = time.perf_counter() - started
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    (out / f"{domain}.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / f"{domain}.md").write_text(markdown_table(result))
    return result


def summary(results: dict[str, dict]) -> str:
    lines = ["# The paper's tables, reproduced", "",
             "Rows from `python benchmarks/reproduce/reproduce.py` (each is `pwconvert compare` on an example agent).",
             "Reward: mean over runs of each run's mean episode reward, +/- standard error across runs.", ""]
    for domain, result in results.items():
        fid = "accuracy %" if result["metric"] == "accuracy" else "MSE"
        lines += [f"## {DOMAINS[domain][1]}", "", f"{result['runs']} runs x {result['episodes']} episodes; {result['data']['episodes']} episodes of data "
                  f"({result['data']['states']} states); {result['seconds']:.0f} s.", "",
                  f"| Method | Reward (here) | {fid} (here) | Reward (paper) | {fid} (paper) |", "|---|---|---|---|---|"]
        for row in result["rows"]:
            here_fid = "N/A" if row["fidelity"] is None else (f"{100 * row['fidelity']['mean']:.2f} ± {100 * row['fidelity']['se']:.2f}" if result["metric"] == "accuracy"
                                                               else f"{row['fidelity']['mean']:.4g} ± {row['fidelity']['se']:.2g}")
            paper = PAPER[domain].get(row["label"])
            paper_reward = "-" if paper is None else f"{paper[0]:.2f} ± {paper[1]:.2f}"
            paper_fid = "-" if paper is None or paper[2] is None else f"{paper[2]:.2f} ± {paper[3]:.2f}"
            lines.append(f"| {row['label']} | {row['reward']['mean']:.2f} ± {row['reward']['se']:.2f} | {here_fid} | {paper_reward} | {paper_fid} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domains", default=",".join(DOMAINS))
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=30)
    args = parser.parse_args()
    results = {}
    for domain in args.domains.split(","):
        print(f"{domain} ...", flush=True)
        results[domain] = run(domain, args.runs, args.episodes)
    previous = {d: json.loads((HERE / "results" / f"{d}.json").read_text()) for d in DOMAINS if d not in results and (HERE / "results" / f"{d}.json").is_file()}
    (HERE / "TABLES.md").write_text(summary({d: {**previous, **results}[d] for d in DOMAINS if d in {**previous, **results}}))
    print(f"wrote {HERE / 'TABLES.md'}")


if __name__ == "__main__":
    main()
