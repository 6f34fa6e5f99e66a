"""clar_rl.models.teachers: 2D image / text teachers for CLAR pre-training, and a cache of their
frozen outputs."""

from clar_rl.models.teachers._base import ImageTeacherOutput, ImageTeacher
from clar_rl.models.teachers._mobilenet import (
    WEIGHTS_SHA256, INSTALL_COMMAND, mobilenet_v2_weights_path, load_mobilenet_v2_state_dict,
    MobileNetV2, MobileNetV2ImageTeacher,
)
from clar_rl.models.teachers._teachers import (
    IMAGE_KINDS, TEXT_KINDS, description_hash, TextTeacher, encode_task_descriptions,
    ScratchImageTower, RandomFrozenImageTower, OpenCLIPImageTeacher, OpenCLIPTextTeacher,
    HFCLIPImageTeacher, HFCLIPTextTeacher, MiniLMTextTeacher,
    PrecomputedTextTeacher, export_text_features, build_image_teacher, build_text_teacher,
    dataset_fingerprint, TeacherFeatureCache,
)

__all__ = [
    "ImageTeacherOutput", "ImageTeacher", "WEIGHTS_SHA256", "INSTALL_COMMAND",
    "mobilenet_v2_weights_path", "load_mobilenet_v2_state_dict", "MobileNetV2",
    "MobileNetV2ImageTeacher", "IMAGE_KINDS", "TEXT_KINDS", "description_hash", "TextTeacher",
    "encode_task_descriptions", "ScratchImageTower", "RandomFrozenImageTower",
    "OpenCLIPImageTeacher", "OpenCLIPTextTeacher", "HFCLIPImageTeacher", "HFCLIPTextTeacher",
    "MiniLMTextTeacher", "PrecomputedTextTeacher", "export_text_features",
    "build_image_teacher", "build_text_teacher", "dataset_fingerprint", "TeacherFeatureCache",
]
