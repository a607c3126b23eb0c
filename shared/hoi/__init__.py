__version__ = "0.1.0"
"""hoi: occlusion-aware, temporally consistent amodal completion of human-object interaction video.

Each step of the method is a module: flow, btf_warping, fusion_attention, occlusion, completion; pipeline runs
them over a sequence; contract reads inputs and writes outputs; synth makes sequences with ground truth."""
