"""Exports for real-time use: the material package (`package`), the decoder as ONNX
(`onnx`) and as a generated GLSL ES 3.0 function with its weight texture (`glsl`).
The web viewer in ``viewer/`` loads the package."""

from .package import MaterialPackage, export_material, load_material_package

__all__ = ["export_material", "load_material_package", "MaterialPackage", "export_onnx",
           "generate_glsl"]


def __getattr__(name):
    if name == "export_onnx":
        from .onnx import export_onnx
        return export_onnx
    if name == "generate_glsl":
        from .glsl import generate_glsl
        return generate_glsl
    raise AttributeError(f"module 'unibtf.export' has no attribute {name!r}")
