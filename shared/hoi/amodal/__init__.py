"""The method, one module per step: flow, BTF warping, fusion attention, occlusion identification, completion,
the feature encoder E, and pipeline, which streams the window over a sequence or a chunk."""
