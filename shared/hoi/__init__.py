"""hoi: occlusion-aware, temporally consistent amodal completion of human-object interaction video.

contract.py reads inputs and writes outputs; amodal/ is the method, one module per step (flow, btf_warping,
fusion_attention, occlusion, completion) and the pipeline that runs them; splat/ reconstructs the completed target in
3D; models/ holds the learned backends; synth/ makes sequences with ground truth; eval/ scores them."""

__version__ = "0.1.0"
