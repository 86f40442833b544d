"""Helpers of the training tests.

FAST: overrides that make the shipped configs fast enough for unit tests on 2 CPU cores (a tiny network
on ~96 × 128 frames); the architecture's structure (pyramid ResNets, pyramid fusion, refiner) is kept.
"""
import pytest
import torch

FAST = [
    "model.norm=group", "model.norm_groups=4", "model.seg_input_downsample=2", "model.seg_width=16",
    "model.seg_aspp_channels=32", "model.seg_aspp_rates=[2,4,6]", "model.crop_size=48", "model.num_points=100",
    "model.resnet_layers=[1,1,1,1]", "model.rgb_width=16", "model.mask_width=16",
    "model.upsample_channels=[32,16,16]", "model.pyramid_fuse_channels=16", "model.rgb_feature_dim=16",
    "model.mask_feature_dim=16", "model.pointnet_dims=[32,64]", "model.fusion_channels=[32,64,64]",
    "model.global_dims=[64,128]", "model.head_dims=[64,32,16]", "model.refiner_point_dims=[32,64]",
    "model.refiner_global_dims=[64,128]", "model.refiner_head_dims=[64,32]",
    "model.icp_iters=0",  # `small`'s depth refinement off: the tests that need it set it
    "train.batch_size=2", "train.workers=0", "train.log_every=1", "train.progress=false",
]



@pytest.fixture
def one_thread():
    """One torch thread for the test: the 2 cores are shared with other jobs, and OpenMP's parallel
    regions slow down many-fold when their threads have to wait for a busy core."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
