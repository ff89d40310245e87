"""What occmae's outputs are worth, measured against ground truth: the pretraining task (:mod:`.masked`: masked
voxels), what the node publishes (:mod:`.online`), the rolling local map beside OctoMap (:mod:`.local_map`) and
the backbone downstream (:mod:`.segment`: per-point segmentation). The ground truth itself is
:mod:`occmae_core.truth`, which training uses too."""
