"""egophi.learn.model: the EgoPHI network and what defines and scores it: `config` (ModelConfig,
LossConfig), the modules (`backbone`, `graph`, `blocks`, `egophi`, `baseline_loop`), `rotation6d`,
`losses`, `metrics` (with `symmetry`, the MPV over an object's symmetries), and its execution
(`compile`: compiled regions; `cuda_graph`: captured forwards and training steps).

May import `egophi.learn.data` (and `egophi.sim`'s public base); never `egophi.learn.train`,
`egophi.learn.evaluate` or the commands.
"""
