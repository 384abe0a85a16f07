"""egophi.learn.evaluate: using a trained network. `predict` runs it over a split (with
`pose_fit`, the optional test-time pose fit) and writes `pictures`; `evaluation` scores
predictions against labels and the `baselines`; `plot` draws training curves;
`view_predictions` serves predictions to the 3D viewer.

May import `egophi.learn.data`, `egophi.learn.model` and `egophi.learn.train` (checkpoints and run
configs); never the commands.
"""
