"""3D viewer of labels and predictions (`egophi-sim view`, `egophi-learn view`).

Owns: reading what is to be viewed (a sequence, a label file, a scene or a dataset, streamed one
sequence and one frame at a time: `source`), the per-vertex colours and force arrows drawn
from it (pure functions: `colors`), the local web viewer (viser, optional extra `view`:
`app`) and the shareable recording (rerun `.rrd`: `export`). Nothing here writes labels.
"""
