"""Write examples/traj.csv: a 40-step trajectory of a position x and a speed v that
speeds over 2 for three steps (t = 12..14) and recovers, staying below x = 1."""

from pathlib import Path

import numpy as np

t = np.arange(40)
x = 0.9 * np.sin(t / 12.0)
v = 1.5 + 0.4 * np.sin(t / 3.0)
v[12:15] = [2.2, 2.4, 2.1]
rows = "\n".join(f"{a:.4f},{b:.4f}" for a, b in zip(x, v))
Path(__file__).with_name("traj.csv").write_text("x,v\n" + rows + "\n")
