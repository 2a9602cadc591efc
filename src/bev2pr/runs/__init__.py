"""The on-disk contract between the commands: run folders (:mod:`.layout`) and what ``predict`` writes in them
(:mod:`.predictions`). Each format has one writer and one reader here, which every command calls; changing a format
means editing one file. Knows no model and no dataset."""
from bev2pr.runs.layout import (
    RunFolderError,
    checkpoint_of,
    config_section,
    find_run,
    find_stage1_run,
    read_config,
    resolve_path,
)
from bev2pr.runs.predictions import (
    PredictionsError,
    read_bev_map,
    read_descriptors,
    read_tokens,
    write_bev_map,
    write_descriptors,
    write_tokens,
)

__all__ = ["PredictionsError", "RunFolderError", "checkpoint_of", "config_section", "find_run", "find_stage1_run",
           "read_bev_map", "read_config", "read_descriptors", "read_tokens", "resolve_path", "write_bev_map",
           "write_descriptors", "write_tokens"]
