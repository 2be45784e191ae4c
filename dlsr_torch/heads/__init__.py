"""Classification heads: a linear L2-SVM on standardized pooled features (Trottier et al., WACV 2017)."""

from dlsr_torch.heads.scaler import FeatureScaler, feature_stats, standardize
from dlsr_torch.heads.svm import LinearSVM, fit_l2svm, linear_decision, signed_labels, squared_hinge_objective

__all__ = [
    "FeatureScaler",
    "feature_stats",
    "standardize",
    "LinearSVM",
    "fit_l2svm",
    "linear_decision",
    "signed_labels",
    "squared_hinge_objective",
]
