r"""GraspNet: a small fully convolutional grasp network with DLSR-initialized first layers.

Architecture (V the view side; every stage keeps the map size a multiple of 4):

======================  =====================================================  ==============
stage                   op                                                     output
======================  =====================================================  ==============
input normalization     ``(x - μ_c) / σ_c``, invalid pixels 0                  (8, V, V)
layer 1                 ``Conv2d(8, K1, 6)`` (padded 2 / 3), threshold CReLU   (2 K1, V, V)
pool 1                  max 3x3, stride 2, pad 1                               (2 K1, V/2, V/2)
layer 2                 ``Conv2d(2 K1, K2, 2)`` (padded 0 / 1), threshold CReLU (2 K2, V/2, V/2)
pool 2                  max 3x3, stride 2, pad 1                               (2 K2, V/4, V/4)
head                    conv 3x3 -> ReLU -> conv 3x3 -> ReLU, x4 bilinear,
                        conv 3x3 to the 5 maps of :mod:`~dlsr_torch.graspnet.targets`  (5, V, V)
======================  =====================================================  ==============

The threshold CReLU ``[relu(a - τ), relu(-a - τ)]`` is soft-thresholding followed by the
polarity split (Coates & Ng 2011): with the layer-1 weights from
:func:`dlsr_torch.detection.folding.whitened_conv` (standardization and ZCA folded in) it is
exactly the ST coder of a :class:`~dlsr_torch.stacking.DictionaryLayer` at every position, and
layer 2 likewise codes layer 1's pooled maps: :meth:`GraspNet.from_stack` loads a fitted
two-layer :class:`~dlsr_torch.stacking.StackedDLSR` whose layers use the ST coder. The same
network with PyTorch's default initialization is the random-init baseline.

Symbols: C = 8 channels, K1, K2 atoms per layer, V view side.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dlsr_torch.errors import ConfigError, ShapeError, check_config_number

__all__ = ["GraspNet", "threshold_crelu"]


def threshold_crelu(a: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
    """Soft threshold then polarity split along dim 1: ``(B, K, ...) -> (B, 2K, ...)``."""
    return torch.cat([F.relu(a - tau), F.relu(-a - tau)], dim=1)


class GraspNet(nn.Module):
    """Per-pixel grasp maps ``(B, 5, V, V)`` from normalized views ``(B, 8, V, V)``.

    Args:
        k1, k2: atoms (filters) of layers 1 and 2.
        tau1, tau2: thresholds of the layers' threshold CReLU (the ST coders' tau).
        head_channels: width of the trainable head.
        n_channels: input channels (8).

    ``input_mean`` / ``input_std`` ``(C,)`` are buffers set by :meth:`set_input_stats`;
    :meth:`normalize` applies them and zeroes invalid pixels.
    """

    def __init__(self, k1: int = 32, k2: int = 32, *, tau1: float = 0.25, tau2: float = 0.25, head_channels: int = 32, n_channels: int = 8):
        super().__init__()
        for name, v in (("k1", k1), ("k2", k2), ("head_channels", head_channels), ("n_channels", n_channels)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        check_config_number("tau1", tau1, positive=False)
        check_config_number("tau2", tau2, positive=False)
        self.k1, self.k2, self.n_channels = k1, k2, n_channels
        self.tau1, self.tau2 = float(tau1), float(tau2)
        self.conv1 = nn.Conv2d(n_channels, k1, 6)
        self.conv2 = nn.Conv2d(2 * k1, k2, 2)
        self.head = nn.Sequential(
            nn.Conv2d(2 * k2, head_channels, 3, padding=1), nn.ReLU(),
            nn.Conv2d(head_channels, head_channels, 3, padding=1), nn.ReLU(),
        )
        self.out = nn.Conv2d(head_channels, 5, 3, padding=1)
        self.register_buffer("input_mean", torch.zeros(n_channels))
        self.register_buffer("input_std", torch.ones(n_channels))
        self._stack_loaded = False  # load_stack folded input_mean / input_std into conv1

    def set_input_stats(self, mean: torch.Tensor, std: torch.Tensor) -> "GraspNet":
        """Set the per-channel input statistics ``(C,)`` that :meth:`normalize` applies.

        Call it before :meth:`load_stack`, which folds them into ``conv1``.

        Raises:
            ShapeError: ``mean`` or ``std`` not ``(C,)``. ConfigError: a stack is loaded already
                (its folded ``conv1`` would no longer match the statistics).
        """
        from dlsr_torch.errors import check_shape

        check_shape(mean, "mean", (self.n_channels,))
        check_shape(std, "std", (self.n_channels,))
        if self._stack_loaded:
            raise ConfigError("set_input_stats after load_stack: conv1 holds the old statistics folded in; set the statistics "
                              "first, then load the stack")
        self.input_mean.copy_(mean)
        self.input_std.copy_(std.clamp_min(1e-6))
        return self

    def normalize(self, views: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``(B, C, V, V)`` raw channels and ``(B, V, V)`` masks -> normalized network input."""
        z = (views - self.input_mean[:, None, None]) / self.input_std[:, None, None]
        return z * mask[:, None].to(z.dtype)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The DLSR part: layers 1 and 2 with their pools, ``(B, 2 K2, V/4, V/4)``."""
        a = threshold_crelu(self.conv1(F.pad(x, (2, 3, 2, 3))), self.tau1)
        a = F.max_pool2d(a, 3, stride=2, padding=1)
        a = threshold_crelu(self.conv2(F.pad(a, (0, 1, 0, 1))), self.tau2)
        return F.max_pool2d(a, 3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw maps ``(B, 5, V, V)``: quality logit, cos 2θ, sin 2θ, width, height."""
        if x.dim() != 4 or x.shape[1] != self.n_channels or x.shape[2] % 4 or x.shape[3] % 4:
            raise ShapeError(f"GraspNet input must be (B, {self.n_channels}, V, V) with V a multiple of 4, got {tuple(x.shape)}")
        h = self.head(self.features(x))
        h = F.interpolate(h, size=x.shape[2:], mode="bilinear", align_corners=False)
        return self.out(h)

    @torch.no_grad()
    def load_stack(self, stack) -> "GraspNet":
        """Load layers 1 and 2 from a fitted two-layer ST :class:`~dlsr_torch.stacking.StackedDLSR`.

        Layer 1's folded conv acts on raw channels; this network's input is normalized
        (``x = z σ + μ``), so ``W' = W σ`` and ``b' = b + Σ W μ``. Its threshold and the second
        layer's are the stack's ST ``tau``.

        Raises:
            ConfigError: not two layers, sizes that differ from this network's, a first layer
                that does not pool 3 x 3 with stride 2, a coder other than ST (only ST is a
                threshold CReLU), or a layer with a ``patch_norm``.
        """
        from dlsr_torch.detection.folding import whitened_conv

        layers = list(stack.layers)
        if len(layers) != 2:
            raise ConfigError(f"GraspNet loads a two-layer stack, got {len(layers)} layers")
        for i, (layer, k) in enumerate(zip(layers, (self.k1, self.k2))):
            spec = layer.coder
            if spec.name != "st":
                raise ConfigError(f"layer {i + 1} of the stack codes with {spec.name!r}; GraspNet's threshold CReLU is the 'st' coder")
            if layer.dictionary.shape[0] != k:
                raise ConfigError(f"layer {i + 1} of the stack has {layer.dictionary.shape[0]} atoms, GraspNet has {k} filters")
            norm = getattr(layer.standardizer, "patch_norm", "none")
            if norm != "none":
                raise ConfigError(f"layer {i + 1} of the stack normalizes each patch (patch_norm={norm!r}), which GraspNet's "
                                  "convolutions cannot do; learn the stack with patch_norm='none'")
        p1, p2 = layers[0].config.patch_size, layers[1].config.patch_size
        if (p1, p2) != (6, 2) or layers[0].config.n_channels != self.n_channels:
            raise ConfigError(f"GraspNet needs 6x6x{self.n_channels} then 2x2 patches, got {p1}x{p1}x{layers[0].config.n_channels} then {p2}x{p2}")
        q = layers[0].config.pool_size
        t = layers[0].config.pool_stride or q
        if (q, t) != (3, 2):  # the pool between GraspNet's two layers: layer 2's atoms were learned on such maps
            raise ConfigError(f"GraspNet max-pools 3x3 with stride 2 after layer 1; the stack's layer 1 pools {q}x{q} with stride {t}")
        c1 = whitened_conv(layers[0], torch.float64)
        # folded where the stack is (the CPU, say), then copied onto this net's device (Lightning
        # has moved the net to the GPU before on_fit_start learns the stack on CPU views)
        std = self.input_std.double().to(c1.weight.device)[None, :, None, None]
        mean = self.input_mean.double().to(c1.weight.device)[None, :, None, None]
        w1 = c1.weight * std
        b1 = c1.bias + (c1.weight * mean).sum(dim=(1, 2, 3))
        c2 = whitened_conv(layers[1], torch.float64)
        self.conv1.weight.copy_(w1.float())
        self.conv1.bias.copy_(b1.float())
        self.conv2.weight.copy_(c2.weight.float())
        self.conv2.bias.copy_(c2.bias.float())
        self.tau1, self.tau2 = layers[0].coder.tau, layers[1].coder.tau
        self._stack_loaded = True
        return self

    def extra_repr(self) -> str:
        return f"k1={self.k1}, k2={self.k2}, tau1={self.tau1}, tau2={self.tau2}"
