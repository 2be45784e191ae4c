"""RGB-D image -> the paper's 8 channels (R, G, B, gray, depth, Nx, Ny, Nz) with a validity mask."""

from dlsr_torch.channels.camera import KINECT_V1, CameraIntrinsics

__all__ = ["CameraIntrinsics", "KINECT_V1"]
