"""unibtf.baselines: the comparison methods of docs/method.md, Baselines.

`pca`: per-material PCA in the preprocessed space at two storage budgets;
`custom_network`: the per-material autoencoder of Rainer et al. 2019 (latent 8).
"""

from .custom_network import CustomNetwork, CustomNetworkConfig, train_custom_network
from .pca import PcaModel, fit_material_pca, fit_pca, total_storage_components

__all__ = ["CustomNetwork", "CustomNetworkConfig", "train_custom_network", "PcaModel", "fit_pca",
           "fit_material_pca", "total_storage_components"]
