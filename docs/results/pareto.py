"""CD-L1 against uniformity for every completion model trained here: docs/img/completion_pareto.png.

Run from the repository root: `.venv/bin/python docs/results/pareto.py`. The numbers are the 60-validation-car
rows of the tables in docs/completion_experiments.md (stages 5-19) and docs/completion.md (stage 4), each
measured by the command given beside its table; this script only plots them. x: PU-GAN uniformity at p = 1.2%
(lower is more uniform), y: CD-L1 x1000 (lower is better). A PCN point and the S2U-Net points trained on the
same steps share a stage number; stage 17's S2U-Net was trained on the same steps as PCN's stage 4, stage 18's
and stage 19's on PCN's stage 12's.
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

# (stage label, CD-L1 x1000, uniformity at 1.2%), from the tables named above
S2UNET = [
    ("4", 10.51, 0.0237), ("5", 10.39, 0.0231), ("6", 10.25, 0.0236), ("6 thin", 10.21, 0.0254),
    ("6 thick", 10.11, 0.0879), ("7", 10.07, 0.0245), ("8", 9.88, 0.0510), ("9", 9.58, 0.0822),
    ("10", 9.66, 0.0771), ("11", 9.66, 0.0992), ("11b", 9.47, 0.1006), ("12", 10.25, 0.0232),
    ("13", 10.25, 0.0240), ("14", 10.24, 0.0230), ("15", 10.22, 0.0252), ("16", 10.37, 0.0293),
    ("17", 10.04, 0.1102), ("18", 10.38, 0.0254), ("19", 9.75, 0.1109),
]
PCN = [
    ("4", 9.79, 0.0512), ("5", 9.76, 0.0560), ("7", 9.40, 0.0711), ("8", 9.29, 0.0852), ("9", 9.18, 0.0868),
    ("10", 9.19, 0.0877), ("11", 8.95, 0.1366), ("12", 9.59, 0.0571), ("16", 9.64, 0.0805),
]
# stage 6's local-only network with its patches split into two layers at test time (+-2, 3, 6 mm), and stage 13's
SPLIT = [("6 +-2mm", 10.07, 0.043), ("6 +-3mm", 9.98, 0.072), ("6 +-6mm", 9.92, 0.118), ("13 +-2mm", 10.08, 0.0434)]
SHIPPED = {"4"}


def main() -> None:
    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=110)
    for rows, colour, marker, name in [(S2UNET, "tab:blue", "o", "S2U-Net (trained)"),
                                       (SPLIT, "tab:cyan", "^", "S2U-Net, patches split at test time"),
                                       (PCN, "tab:red", "s", "PCN (trained)")]:
        ax.scatter([r[2] for r in rows], [r[1] for r in rows], c=colour, marker=marker, s=36, label=name, zorder=3)
        for label, cd, uni in rows:
            weight = "bold" if label in SHIPPED and marker != "^" else "normal"
            ax.annotate(label, (uni, cd), textcoords="offset points", xytext=(4, 3), fontsize=7, weight=weight)
    ax.set_xlabel("PU-GAN uniformity at p = 1.2% (lower = more uniform)")
    ax.set_ylabel("CD-L1 x1000 (lower = better)")
    ax.set_title("60 validation cars, every stage trained here (bold: the shipped pair)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig("docs/img/completion_pareto.png")


if __name__ == "__main__":
    main()
