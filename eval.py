"""Evaluate a trained Q-table or the LQR baseline: table, eval.json, figures.

python eval.py ckpt/                      # latest checkpoint, 100 fresh episodes
python eval.py ckpt/ --video --perturb    # plus an MP4 and the robustness study
python eval.py --controller lqr --robot model1 --episodes 64 --json out.json
"""

from __future__ import annotations

import os
import sys

# MuJoCo picks its GL backend when first imported; osmesa renders without a display.
os.environ.setdefault("MUJOCO_GL", "osmesa")

from mjxpend.evalcli import main

if __name__ == "__main__":
    sys.exit(main())
