"""egophi.learn.train: training. `run_config` the run's `TrainConfig`; `checkpoint` saving and
loading; `distributed` DDP set-up and collectives; `train_loop` the steps, validation and
checkpoints of one run; `fit` the entry points `fit` / `fit_ddp`.

May import `egophi.learn.data` and `egophi.learn.model` (and `egophi.sim`'s public base); never
`egophi.learn.evaluate` or the commands.
"""
