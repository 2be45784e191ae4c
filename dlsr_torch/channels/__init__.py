"""RGB-D image -> the paper's 8 channels (R, G, B, gray, depth, Nx, Ny, Nz) with a validity mask."""

from dlsr_torch.channels.camera import KINECT_V1, CameraIntrinsics
from dlsr_torch.channels.normals import depth_normals, depth_to_points
from dlsr_torch.channels.rgbd import BT601, CHANNEL_NAMES, RGBDChannels, rgbd_to_channels

__all__ = [
    "CameraIntrinsics",
    "KINECT_V1",
    "depth_normals",
    "depth_to_points",
    "rgbd_to_channels",
    "RGBDChannels",
    "CHANNEL_NAMES",
    "BT601",
]
