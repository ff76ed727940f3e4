"""Shared test set-up: never reach for the network, keep caches in a temporary folder."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("HF_HOME", tempfile.mkdtemp(prefix="rehab-hf-"))
os.environ.setdefault("MPLBACKEND", "Agg")
