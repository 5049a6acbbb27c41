"""Material segmentation: source label sets, mappings to materials, an ONNX segmenter.

``OnnxSegmenter`` needs the optional ``[onnx]`` extra (onnxruntime); importing this
package does not (onnxruntime is imported when a segmenter is built).
"""

from .mappings import (
    PRESETS,
    Mapping,
    SourceLabels,
    ade20k_labels,
    ade20k_mapping,
    cityscapes_labels,
    cityscapes_mapping,
    load_mapping,
    map_colors,
    map_ids,
    mapping_from_dict,
    materials_mapping,
    preset,
    resolve_mapping,
)
from .onnx import OnnxSegmenter, SegmenterConfig, SegmenterUnavailable, load_config, read_photo, sidecar_path

__all__ = [
    "PRESETS", "Mapping", "SourceLabels", "ade20k_labels", "ade20k_mapping", "cityscapes_labels", "cityscapes_mapping",
    "load_mapping", "map_colors", "map_ids", "mapping_from_dict", "materials_mapping", "preset", "resolve_mapping",
    "OnnxSegmenter", "SegmenterConfig", "SegmenterUnavailable", "load_config", "read_photo", "sidecar_path",
]
