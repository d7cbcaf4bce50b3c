"""unibtf.evaluate: the paper's Table 1, Fig. 7 and Fig. 4-style sheet on held-out materials.

`metrics` (MSE x 1e4 preprocessed, linear-RGB PSNR), `methods` (universal codec, custom
network, PCA as comparable rows), `tables`, `figures`, and `report.evaluate_materials`,
the whole job behind ``unibtf evaluate``.
"""

from .metrics import ErrorAccumulator, mse_x1e4, psnr_db, psnr_peak
from .report import (
    EvaluationConfig,
    EvaluationResult,
    evaluate_materials,
    held_out_materials,
    open_material,
    quick_config,
)

__all__ = ["ErrorAccumulator", "mse_x1e4", "psnr_db", "psnr_peak", "EvaluationConfig",
           "EvaluationResult", "evaluate_materials", "held_out_materials", "open_material",
           "quick_config"]
