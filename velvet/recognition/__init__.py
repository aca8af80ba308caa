"""Recognition of database objects in RGB-D frames (after Vaskevicius et al., ICRA 2012).

Python API::

    from velvet.recognition import (train_feature_model, TrainingView, render_mesh_views, FeatureModel,
                                    ObjectModel, ModelLibrary, load_models, recognize, RecognitionConfig)
    model = train_feature_model(name, mesh, views, config=TrainingConfig())      # -> FeatureModel
    db.add_feature_model(name, kind=MODEL_KIND, data=model.to_bytes(), config=..., format_version=FORMAT_VERSION)
    library = ModelLibrary.build(load_models(db, names))                          # once
    result = recognize(frame, library, config=RecognitionConfig(), recorder=rec)  # per frame
    for d in result.detections: d.name, d.score, d.T_camera_object, d.evidence
"""

from .config import (FeatureConfig, HypothesisConfig, MatchingConfig, RecognitionConfig, RefinementConfig,
                     SegmentationConfig, TrainingConfig, VerificationConfig)
from .library import ModelLibrary, ObjectModel, load_models
from .model import FORMAT_VERSION, MODEL_KIND, FeatureModel, FeatureModelFormatError, RecognitionError
from .pipeline import recognize, warm_up
from .results import Detection, Evidence, RecognitionResult
from .training import TrainingView, render_mesh_views, train_feature_model

__all__ = ["FeatureConfig", "HypothesisConfig", "MatchingConfig", "RecognitionConfig", "RefinementConfig",
           "SegmentationConfig", "TrainingConfig", "VerificationConfig", "ModelLibrary", "ObjectModel",
           "load_models", "FORMAT_VERSION", "MODEL_KIND", "FeatureModel", "FeatureModelFormatError",
           "RecognitionError", "recognize", "Detection", "Evidence", "RecognitionResult", "TrainingView",
           "render_mesh_views", "train_feature_model", "warm_up"]
