"""Batched grasp evaluation at scale: specs, resumable runs (local processes or Ray), summaries."""

from torch_gpis.evaluation.dataset import episodes_to_tensors, load_episodes
from torch_gpis.evaluation.grasp_dataset import (
    GraspDataset,
    collate_episodes,
    flatten_lifts,
    split_by_object,
)
from torch_gpis.evaluation.runner import run_evaluation
from torch_gpis.evaluation.specs import EpisodeSpec, make_specs
from torch_gpis.evaluation.summary import format_table, summarize, wilson_interval

__all__ = [
    "EpisodeSpec",
    "GraspDataset",
    "collate_episodes",
    "episodes_to_tensors",
    "flatten_lifts",
    "format_table",
    "load_episodes",
    "make_specs",
    "run_evaluation",
    "split_by_object",
    "summarize",
    "wilson_interval",
]
