"""AutoIntervene from Python: the visual-action memory, the monitor, calibration and policy
packages, over the same Rust engine as the `autointervene` command line (so the numbers are
the command line's: thresholds JSON byte for byte, replay events line for line).

Arrays are numpy arrays (or anything ``numpy.asarray`` reads, such as CPU torch tensors).
Float32 C-contiguous arrays are read in place; float64 and float16 are converted. A wrong
dtype, rank or shape, or any NaN or infinity, raises ``ValueError`` naming the argument.
Errors of the engine (files, configs, memories, packages) raise :class:`AutoInterveneError`
with the command line's message. Retrieval, builds, calibration and policy inference release
the GIL (an array must not be modified by another thread while a call reads it); every object
may be shared between threads.
"""

from __future__ import annotations

import os
from typing import Any, Iterable, Literal, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

PathLike = Union[str, os.PathLike[str]]
ArrayLike = npt.ArrayLike
Mode = Literal["policy", "operator"]
TrajectoryArg = Union[PathLike, "Trajectory", Sequence[Union[PathLike, "Trajectory"]]]

class AutoInterveneError(Exception):
    """An error of the engine: the message is the command line's."""

class Config:
    """A monitor configuration (SPEC section 8). ``Config()`` is the paper's defaults."""

    def __init__(self) -> None: ...
    @staticmethod
    def load(path: PathLike) -> Config:
        """Reads and validates a config TOML file (unknown keys and out-of-range values are errors)."""
    @staticmethod
    def parse(text: str, origin: str = "<string>") -> Config:
        """Parses and validates config TOML text; ``origin`` names it in errors."""
    @property
    def views(self) -> int:
        """``C``: camera views."""
    @property
    def chunk_steps(self) -> int:
        """``H_r``: actions per memory entry."""
    def to_dict(self) -> dict[str, Any]:
        """Every setting: ``{"monitor": ..., "schedule": ..., "calibration": ...}``."""

class Trajectory:
    """A trajectory from arrays (SPEC section 1), checked like a file.

    ``embeddings [T, C, D]`` (any scale; normalised per view by the engine), ``actions [T, A]``
    (memory inputs), ``proposals [T, H', A]`` (calibration and replay inputs). At least one of
    ``actions`` and ``proposals`` is required. ``source`` is ``"demo"`` or ``"intervention"``.
    """

    def __init__(
        self,
        embeddings: ArrayLike,
        actions: ArrayLike | None = None,
        proposals: ArrayLike | None = None,
        *,
        name: str = "trajectory",
        task: str | None = None,
        source: Literal["demo", "intervention"] | None = None,
        success: bool | None = None,
    ) -> None: ...
    @staticmethod
    def load(path: PathLike, role: Literal["memory", "query"] = "memory", chunk_steps: int = 1) -> Trajectory:
        """Reads a ``.safetensors`` trajectory: ``"memory"`` needs actions, ``"query"`` proposals of ``chunk_steps`` or more."""
    def save(self, path: PathLike, embeddings_f16: bool = False) -> None:
        """Writes the file the command line reads (whole or not at all)."""
    @property
    def name(self) -> str: ...
    @property
    def steps(self) -> int: ...
    @property
    def views(self) -> int: ...
    @property
    def dim(self) -> int: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def task(self) -> str | None: ...
    @property
    def embeddings(self) -> npt.NDArray[np.float32]:
        """``[T, C, D]`` (a copy)."""
    @property
    def actions(self) -> npt.NDArray[np.float32] | None:
        """``[T, A]`` (a copy)."""
    @property
    def proposals(self) -> npt.NDArray[np.float32] | None:
        """``[T, H', A]`` (a copy)."""

class Memory:
    """The visual-action memory (SPEC section 2), the command line's memory file format."""

    @staticmethod
    def build(
        trajectories: TrajectoryArg,
        config: Config | PathLike,
        *,
        dtype: Literal["f32", "f16"] = "f32",
        shard_entries: int | None = None,
        compact_tier: bool = False,
        out: PathLike | None = None,
    ) -> Memory:
        """Builds a memory with the config's ``H_r`` from trajectory files, directories (every
        ``*.safetensors``, sorted by name) or :class:`Trajectory` objects, in order; writes it to
        ``out`` when given. ``compact_tier`` also stores the int8 tier that pruned CPU searches
        scan first (the answers are the same; ``memory build --compact-tier``)."""
    @staticmethod
    def open(path: PathLike) -> Memory:
        """Opens (memory-maps and checks) a memory file."""
    def append(self, trajectories: TrajectoryArg, *, out: PathLike | None = None) -> Memory:
        """A new memory holding this one's entries, then the new trajectories' (sigma recomputed)."""
    def save(self, path: PathLike) -> None:
        """Writes the memory file (whole or not at all)."""
    def info(self) -> dict[str, Any]:
        """What ``autointervene memory info --json`` prints."""
    def __len__(self) -> int:
        """Number of entries."""
    @property
    def views(self) -> int: ...
    @property
    def dim(self) -> int: ...
    @property
    def chunk_steps(self) -> int: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def dtype(self) -> str: ...
    @property
    def trajectories(self) -> list[str]:
        """Trajectory names, in entry order (the names in ``Evaluation.references``)."""
    @property
    def sigma(self) -> npt.NDArray[np.float64]:
        """Per-dimension action standard deviation ``[A]``."""

class Thresholds:
    """Thresholds of both modes: the JSON ``autointervene calibrate`` writes."""

    def __init__(
        self,
        policy_visual_support: float,
        policy_action_risk: float,
        operator_visual_support: float,
        operator_action_risk: float,
    ) -> None: ...
    @staticmethod
    def load(path: PathLike) -> Thresholds: ...
    @staticmethod
    def parse(text: str, origin: str = "<string>") -> Thresholds: ...
    def save(self, path: PathLike) -> None:
        """Writes the JSON file (whole or not at all)."""
    def to_json(self) -> str:
        """The command line's JSON, byte for byte."""
    def to_dict(self) -> dict[str, dict[str, float]]: ...
    @property
    def policy(self) -> dict[str, float]:
        """``{"visual_support": theta_s, "action_risk": theta_r, "samples": n}``."""
    @property
    def operator(self) -> dict[str, float]: ...
    def __eq__(self, other: object) -> bool: ...

class Evaluation:
    """One evaluation: the fields of a line of ``autointervene replay`` (SPEC section 9)."""

    @property
    def frame(self) -> int:
        """The step ``t`` decided."""
    @property
    def mode(self) -> Mode:
        """The mode it was evaluated in."""
    @property
    def visual_support(self) -> float | None:
        """``s`` (``None`` when the retrieval set was empty)."""
    @property
    def action_risk(self) -> float | None:
        """``r``."""
    @property
    def action_risk_smoothed(self) -> float | None:
        """``r_bar``: the mean of the last ``W`` risks in this control interval."""
    @property
    def group(self) -> int | None:
        """``g*``: the action group with the largest risk."""
    @property
    def references(self) -> list[tuple[str, int]]:
        """``P_{g*}`` as ``(trajectory_name, u)``, ascending distance."""
    @property
    def accepted(self) -> bool: ...
    @property
    def reason(self) -> Literal["accepted", "rejected", "empty", "exhausted"]: ...
    @property
    def counter(self) -> int:
        """The persistence counter after the decision."""
    @property
    def authority(self) -> Mode:
        """Who executes the step decided (after the decision)."""
    @property
    def switched(self) -> bool:
        """Whether authority changed here."""
    @property
    def windows_initialised(self) -> bool: ...
    @property
    def windows_updated(self) -> bool: ...
    def to_json(self) -> str:
        """The replay line, byte for byte."""
    def to_dict(self) -> dict[str, Any]: ...

class Monitor:
    """The AutoIntervene monitor over a memory (SPEC sections 3 to 5).

    ``backend``: ``"auto"`` (a hardware GPU if present, else the CPU), ``"gpu"`` or ``"cpu"``.
    ``task`` restricts retrieval to one task's trajectories (sigma, the action normalisation,
    stays the whole memory's, as with the command line's ``--task``). ``thresholds=None``
    accepts nothing (as in calibration).
    """

    def __init__(
        self,
        memory: Memory | PathLike,
        config: Config | PathLike,
        thresholds: Thresholds | PathLike | None = None,
        *,
        backend: Literal["auto", "gpu", "cpu"] = "auto",
        task: str | None = None,
        start: Mode = "policy",
        threads: int | None = None,
        switching: bool = True,
    ) -> None: ...
    def evaluate(self, embeddings: ArrayLike, chunk: ArrayLike, step: int) -> Evaluation:
        """Scores the proposal deciding step ``step``: ``embeddings [C, D]``, ``chunk [H, A]``
        with ``H >= H_r`` (robot units). Call it on the schedule of SPEC section 6 (every
        ``stride`` steps of the current authority); the result's ``authority`` says who
        executes step ``step``."""
    @property
    def authority(self) -> Mode: ...
    def reset(self, start: Mode = "policy") -> None:
        """Starts a new episode with ``start`` in control."""
    def force_authority(self, mode: Mode) -> None:
        """Forces authority (an operator's manual take-over or release)."""
    def set_switching(self, on: bool) -> None:
        """Switching off: authority never changes by itself (``replay --forced``)."""
    @property
    def backend(self) -> str: ...
    @property
    def backend_reason(self) -> str: ...
    @property
    def memory(self) -> Memory: ...

def calibrate(
    memory: Memory | PathLike,
    config: Config | PathLike,
    trajectories: TrajectoryArg,
    *,
    backend: Literal["auto", "gpu", "cpu"] = "auto",
    task: str | None = None,
    threads: int | None = None,
) -> Thresholds:
    """Thresholds from held-out trajectories with proposals, exactly as ``autointervene calibrate``."""

def replay(
    memory: Memory | PathLike,
    config: Config | PathLike,
    thresholds: Thresholds | PathLike,
    trajectory: PathLike | Trajectory,
    *,
    start: Mode = "policy",
    forced: bool = False,
    backend: Literal["auto", "gpu", "cpu"] = "auto",
    task: str | None = None,
    threads: int | None = None,
) -> list[Evaluation]:
    """The evaluations ``autointervene replay`` prints, on its fixed schedule."""

def evaluate(
    task: str,
    policy: PathLike,
    memory: PathLike,
    thresholds: PathLike,
    config: PathLike,
    out: PathLike,
    *,
    episodes: int = 25,
    first_episode: int = 200000,
    seed: int = 0,
    perturbation: str = "none",
    monitor: Literal["none", "autointervene", "lazydagger", "rnd", "human"] = "autointervene",
    baseline: PathLike | None = None,
    width: int = 320,
    height: int = 240,
    jobs: int = 1,
) -> dict[str, Any]:
    """Episodes of the simulated rig, as ``autointervene sim eval`` runs them (recordings,
    ``episodes.jsonl`` and ``summary.json`` in ``out``; resumable), returning the summary. Only in
    a wheel built with the cargo feature ``sim`` (``maturin build --features sim``), which needs
    the ``mujoco`` wheel (``pip install autointervene[sim]``)."""

class Policy:
    """A policy package (``policy_adapters/README.md``) run through ONNX Runtime.

    ``ORT_DYLIB_PATH`` must name ``libonnxruntime`` (the ``onnxruntime`` wheel's
    ``onnxruntime/capi/libonnxruntime.so.*``).
    """

    @staticmethod
    def load(
        path: PathLike,
        *,
        runtime: Literal["ort", "tch"] | None = None,
        device: str | None = None,
        threads: int | None = None,
        seed: int | None = None,
    ) -> Policy:
        """Loads and validates a package (one probe proposal included)."""
    def propose(
        self, images: ArrayLike, state: ArrayLike
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """``images [C, 3, H, W]`` RGB (uint8, or float in [0, 1]), ``state [28]`` ->
        ``(embeddings [C, D], chunk [H, A])``."""
    def embed(self, images: ArrayLike, state: ArrayLike) -> npt.NDArray[np.float32]:
        """The ``[C, D]`` embeddings alone."""
    def reset(self) -> None:
        """Forgets the observation history (on every return of control to the policy)."""
    def reseed(self, seed: int | None = None) -> None: ...
    @property
    def cameras(self) -> list[str]: ...
    @property
    def embedding_dim(self) -> int: ...
    @property
    def horizon(self) -> int: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def image_size(self) -> tuple[int, int]: ...
