"""egophi.learn.data: the learning data. `data_reader` reads a dataset's sequences, dense labels
and objects; `data_stats` its force scales and contact frequencies; `sampling` the one-object
batches and loaders; `augment` the image augmentation; `dataset` the `EgoPHIDataset` samples and
their `collate` (the batch contract of docs/INTERFACES.md).

Imports `egophi.sim`'s public base only; nothing of `egophi.learn` (the lowest learn stage).
"""
