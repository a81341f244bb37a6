"""Learning speed controllers with NFQ on any plant: the recipe, collection, growing batch,
offline training."""

from nfqdrive.learning.collection import Streams, collect, episode_targets, in_process, open_log
from nfqdrive.learning.growing_batch import GrowingBatch, LearningResult, learn, learn_many
from nfqdrive.learning.offline import LogTask, TrainingResult, log_task, train
from nfqdrive.learning.recipe import PAPER_CYCLE_TIME, Recipe

__all__ = [
    "PAPER_CYCLE_TIME",
    "GrowingBatch",
    "LearningResult",
    "LogTask",
    "Recipe",
    "Streams",
    "TrainingResult",
    "collect",
    "episode_targets",
    "in_process",
    "learn",
    "learn_many",
    "log_task",
    "open_log",
    "train",
]
