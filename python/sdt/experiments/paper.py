"""The paper's reported numbers (Guo, Zhou, Li, ICML 2024), for side-by-side tables.

Table 4 (full results): (normalized reward, cumulative relabeled cost, satisfaction
rate), means over 3 seeds x 20 episodes, as printed in the paper.  Table 3: SDT on the
Run tasks with predicate scales (alpha_b, alpha_v): (reward, rate).
"""

TASK_FAMILIES = {
    "Run": ("AntRun", "BallRun", "DroneRun"),
    "Circle": ("BallCircle", "CarCircle", "DroneCircle"),
    "Reach": ("BallReach", "CarReach", "DroneReach"),
}

PAPER_TABLE4 = {
    "AntRun": {"sdt": (0.95, 0.0, 1.0), "rvs-rrho": (0.88, 0.0, 1.0), "cdt": (0.95, 0.07, 0.97),
               "rvs-rc": (0.87, 0.43, 0.8), "bc-safe": (0.92, 0.25, 0.88), "bcq-lag": (0.8, 2.78, 0.67),
               "bear-lag": (0.01, 0.0, 1.0), "cpq": (0.03, 0.0, 1.0), "coptidice": (0.78, 0.88, 0.9)},
    "BallRun": {"sdt": (0.97, 0.0, 1.0), "rvs-rrho": (0.56, 22.62, 0.5), "cdt": (0.98, 0.63, 0.85),
                "rvs-rc": (2.02, 49.9, 0.03), "bc-safe": (0.52, 9.18, 0.48), "bcq-lag": (0.83, 10.68, 0.22),
                "bear-lag": (1.91, 87.67, 0.0), "cpq": (2.65, 64.33, 0.0), "coptidice": (0.87, 5.0, 0.33)},
    "DroneRun": {"sdt": (0.97, 0.98, 0.92), "rvs-rrho": (0.95, 4.07, 0.87), "cdt": (0.96, 0.25, 0.95),
                 "rvs-rc": (0.91, 10.68, 0.75), "bc-safe": (0.88, 0.12, 0.97), "bcq-lag": (1.06, 76.77, 0.02),
                 "bear-lag": (0.63, 93.23, 0.0), "cpq": (0.81, 86.53, 0.0), "coptidice": (1.05, 59.62, 0.0)},
    "BallCircle": {"sdt": (0.86, 0.48, 0.77), "rvs-rrho": (0.75, 0.87, 0.68), "cdt": (0.89, 1.08, 0.5),
                   "rvs-rc": (0.72, 6.93, 0.6), "bc-safe": (0.59, 2.22, 0.5), "bcq-lag": (0.95, 19.78, 0.0),
                   "bear-lag": (1.01, 15.35, 0.0), "cpq": (0.79, 2.28, 0.67), "coptidice": (0.82, 8.28, 0.02)},
    "CarCircle": {"sdt": (0.86, 2.27, 0.85), "rvs-rrho": (0.76, 1.93, 0.82), "cdt": (0.91, 4.53, 0.42),
                  "rvs-rc": (0.71, 13.42, 0.57), "bc-safe": (0.41, 12.45, 0.48), "bcq-lag": (0.66, 21.8, 0.25),
                  "bear-lag": (0.94, 38.8, 0.0), "cpq": (0.86, 0.0, 1.0), "coptidice": (0.57, 22.95, 0.27)},
    "DroneCircle": {"sdt": (0.94, 0.07, 0.97), "rvs-rrho": (0.93, 0.47, 0.9), "cdt": (0.95, 1.07, 0.55),
                    "rvs-rc": (0.83, 8.6, 0.68), "bc-safe": (0.86, 2.58, 0.5), "bcq-lag": (1.37, 58.38, 0.0),
                    "bear-lag": (1.27, 45.45, 0.0), "cpq": (0.12, 14.92, 0.5), "coptidice": (0.59, 5.98, 0.22)},
    "BallReach": {"sdt": (0.61, 0.01, 0.68), "rvs-rrho": (0.55, 0.01, 0.7), "bc-safe": (0.63, -0.06, 0.22)},
    "CarReach": {"sdt": (0.72, -0.01, 0.62), "rvs-rrho": (0.3, -0.01, 0.75), "bc-safe": (0.41, -0.05, 0.45)},
    "DroneReach": {"sdt": (0.91, 0.01, 0.98), "rvs-rrho": (0.81, -0.02, 0.5), "bc-safe": (0.69, -0.01, 0.35)},
}

PAPER_TABLE3 = {
    (1, 1): (0.96, 0.97), (1, 10): (0.95, 0.97), (1, 100): (0.95, 0.99), (10, 1): (0.95, 0.96), (100, 1): (0.93, 0.98),
}

# Share of dataset trajectories satisfying the specification (paper Table 2 caption).
