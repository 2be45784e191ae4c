"""dlsr_torch: grasp locations in RGB-D images by dictionary learning and sparse representation.

The method of Trottier, Giguere and Chaib-draa, "Sparse Dictionary Learning for Identifying
Grasp Locations", WACV 2017, in batched, device-agnostic PyTorch. The subpackages follow the
data flow:

    data -> channels -> geometry / crops -> patches (standardize, ZCA) -> dictionaries / coding
    -> pooling -> heads (L2-SVM) -> detection -> metrics; stacking and export go beyond the paper.

Glossary of tensor symbols used in every docstring:

    B  images in a batch            C  channels (8: R, G, B, K=gray, D=depth, Nx, Ny, Nz)
    H, W  image height, width       S  crop side (24)        p  patch side (6)
    N  samples (patches or rectangles)  P = C*p*p patch length (288)
    K  dictionary atoms (300)       L  patches per crop       M  ground-truth rectangles

One convention everywhere: patches ``x`` are ``(N, P)``, a dictionary is ``(K, P)`` with unit-norm
rows (the layout of a conv weight ``(K, C, p, p)`` flattened), codes are ``(N, K)``.
Rectangles: see :mod:`dlsr_torch.geometry.formats`.
"""

__version__ = "0.1.0"
