"""Run the paper's case studies as scenario episodes and remake its figures in its spirit.

    python scripts/reproduce_paper.py --out results/paper [--seed 0]

Each case is a preset of envs/ (static obstacle, overtaking, Case 2 lane change and car following, the
curve with a stop line); the figures and the measured figures (paper.json) land in --out.
"""

import argparse

from cilqr_agent.scenarios.paper import CASES, reproduce


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated, default: all")
    args = parser.parse_args()
    reproduce(args.out, seed=args.seed, cases=args.cases.split(","))
    print(f"figures: {args.out}/*.png, figures measured: {args.out}/paper.json")


if __name__ == "__main__":
    main()
