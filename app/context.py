"""What every frontend of one process shares: the data, the models, the inference worker, the scene metrics."""

from __future__ import annotations

from dataclasses import dataclass, field

from app.frame_source import FrameSource
from app.inference import InferenceKey, InferenceWorker
from app.metrics_panel import SceneMetricsCache
from app.models import ModelZoo
from app.prediction import Prediction


@dataclass
class AppContext:
    source: FrameSource
    zoo: ModelZoo
    worker: InferenceWorker
    scene_metrics: SceneMetricsCache = field(default_factory=SceneMetricsCache)

    @classmethod
    def create(cls, source: FrameSource, zoo: ModelZoo) -> "AppContext":
        def predict(key: InferenceKey) -> Prediction:
            # Each model reads the sample assembled with its own sweep counts, not the displayed ones.
            return zoo.predict(source.frame(key.sample_token, zoo.input_for(key.settings)), key.settings)

        return cls(source, zoo, InferenceWorker(predict))

    def close(self) -> None:
        self.worker.close()
