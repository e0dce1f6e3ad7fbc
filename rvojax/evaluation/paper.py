"""The paper's reported numbers (Han et al., RA-L 2022), the reference column of every
report and figure.

Paper Table III (circle: 9 m x 9 m, radius 4 m; random: 10 m x 10 m; sensing range 4 m;
100 episodes): ``(success rate, travel time mean, std (steps), speed mean, std (m/s))``.
Read from the paper's LaTeX source (docs/method.md section 7 quotes the RL-RVO means and
the NH-ORCA success rates). The 8-robot entries (and the corridor's only one) are RL-RVO's
row of Table IV (the ablation), which gives no standard deviations (NaN).
"""

from __future__ import annotations

import math

PaperTable = dict[str, dict[str, dict[int, tuple[float, ...]]]]

PAPER_RESULTS: PaperTable = {
    "RL-RVO": {
        "circle": {
            6: (1.00, 78.29, 4.48, 1.09, 0.06),
            10: (0.99, 90.23, 4.16, 0.98, 0.04),
            14: (0.97, 103.13, 5.04, 0.88, 0.04),
            16: (0.93, 111.75, 7.88, 0.83, 0.05),
            20: (0.90, 128.62, 9.52, 0.76, 0.07),
            8: (1.00, 83.75, math.nan, 1.04, math.nan),
        },
        "random": {
            6: (1.00, 75.24, 17.59, 0.75, 0.13),
            10: (0.98, 85.88, 13.49, 0.70, 0.11),
            14: (0.97, 95.88, 17.12, 0.63, 0.10),
            16: (0.96, 106.91, 25.10, 0.60, 0.12),
            20: (0.92, 115.25, 21.22, 0.56, 0.13),
            8: (1.00, 79.71, math.nan, 0.73, math.nan),
        },
        "corridor": {8: (0.89, 84.23, math.nan, 0.89, math.nan)},
    },
    "NH-ORCA": {
        "circle": {
            6: (1.00, 79.26, 6.63, 1.15, 0.09),
            10: (1.00, 91.32, 20.30, 0.94, 0.12),
            14: (0.97, 116.25, 16.59, 0.77, 0.10),
            16: (0.89, 130.43, 25.04, 0.72, 0.12),
            20: (0.80, 143.51, 27.89, 0.70, 0.13),
        },
        "random": {
            6: (0.94, 77.41, 15.49, 0.82, 0.12),
            10: (0.92, 92.53, 23.38, 0.68, 0.19),
            14: (0.84, 97.38, 32.55, 0.62, 0.17),
            16: (0.70, 109.41, 35.18, 0.57, 0.21),
            20: (0.65, 122.33, 39.96, 0.52, 0.21),
        },
    },
}


def paper_json() -> dict[str, dict[str, dict[str, list[float]]]]:
    """:data:`PAPER_RESULTS` as written to ``results.json``: robot numbers as string keys,
    rows as lists (NaN stays NaN here; the writer turns it into ``null``)."""
    return {
        method: {s: {str(n): list(v) for n, v in rows.items()} for s, rows in scenarios.items()}
        for method, scenarios in PAPER_RESULTS.items()
    }
