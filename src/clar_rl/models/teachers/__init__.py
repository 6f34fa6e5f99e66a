"""clar_rl.models.teachers: 2D image / text teachers for CLAR pre-training, and a cache of their
frozen outputs."""

from clar_rl.models.teachers._mobilenet import (
    INSTALL_COMMAND, mobilenet_v2_weights_path, MobileNetV2, MobileNetV2ImageTeacher,
)
from clar_rl.models.teachers._teachers import (
    TextTeacher, encode_task_descriptions, ScratchImageTower, RandomFrozenImageTower, PrecomputedTextTeacher,
    export_text_features, build_image_teacher, build_text_teacher, dataset_fingerprint, TeacherFeatureCache,
)

__all__ = [
    "INSTALL_COMMAND", "mobilenet_v2_weights_path", "MobileNetV2", "MobileNetV2ImageTeacher", "TextTeacher",
    "encode_task_descriptions", "ScratchImageTower", "RandomFrozenImageTower", "PrecomputedTextTeacher",
    "export_text_features", "build_image_teacher", "build_text_teacher", "dataset_fingerprint", "TeacherFeatureCache",
]
