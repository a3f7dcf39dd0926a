"""What counting transitions instead of trajectories does to an annotation's Γ± (issue 11).

    python benchmarks/occupancy_unit.py --store /work/bench/store --annotations quality-a0.1 quality-a0.3

Theorem 2 counts trajectories. A discriminator that draws transitions uniformly sees each
side's expert fraction weighted by episode length. For each annotation this prints both
fractions, the mean episode lengths, and eq. 8's fixed point per transition with the α the
annotation was made with: (1+α)/(2α) p+ − (1−α)/(2α) p− written as a p_E + b p_NE with the
per-transition fractions (per trajectory it is exactly p_E), and the α that would make it
p_E. Reads the ground truth: evaluation only.
"""

from __future__ import annotations

import argparse

import numpy as np

from vpil_data.artifacts.store import Store
from vpil_data.kinds import Annotation


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", default="vpil-store")
    parser.add_argument("--annotations", nargs="+", required=True)
    args = parser.parse_args()
    store = Store(args.store)
    print("| annotation | α | Γ+ expert: by trajectory / by transition | Γ− expert: by trajectory / by transition | "
          "mean length: expert / non-expert | eq. 8's fixed point per transition | α that would make it p_E |")
    print("|---|---|---|---|---|---|---|")
    for ref in args.annotations:
        annotation = Annotation.resolve(store, ref)
        alpha = annotation.config["alpha"]
        pool = Annotation.of(annotation).pool()
        episodes = {r["id"]: r for r in pool.episodes()}
        sides = [np.array(ids) for ids in Annotation.of(annotation).gamma_episodes()]
        expert = [np.array([episodes[i]["tier"] == "expert" for i in ids]) for ids in sides]
        length = [np.array([episodes[i]["length"] for i in ids], dtype=float) for ids in sides]
        (c, d), (ct, dt) = ([e.mean() for e in expert], [(e * n).sum() / n.sum() for e, n in zip(expert, length)])
        a = ((1 + alpha) * ct - (1 - alpha) * dt) / (2 * alpha)  # Theorem 2's inversion, per transition
        all_length = np.concatenate(length)
        all_expert = np.concatenate(expert)
        print(f"| {annotation.ref} | {alpha} | {c:.2f} / {ct:.2f} | {d:.2f} / {dt:.2f} | "
              f"{all_length[all_expert].mean():.0f} / {all_length[~all_expert].mean():.0f} | "
              f"{a:.2f} p_E {1 - a:+.2f} p_NE | {(ct - dt) / (2 - ct - dt):.3f} |")


if __name__ == "__main__":
    main()
