"""Shape features s = f(c̄): the interface, PCA (the baseline) and the DAE (the paper's method)."""
from rodservo.controller.features.base import FeatureMap, data_hash
from rodservo.controller.features.dae import DAEFeatures
from rodservo.controller.features.pca import PCAFeatures

__all__ = ["FeatureMap", "PCAFeatures", "DAEFeatures", "data_hash"]
