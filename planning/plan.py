"""The plan (DESIGN §6 JSON) and the observed state a re-plan starts from."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planning.job import Job, job_from_dict, job_to_dict
from planning.stages import N_SHAPE, PlanNode
from planning.validate import ConfigError

NODE_KEYS = ("stage", "k", "s0", "Ltilde", "l", "psi", "base", "gripper", "tcp", "q", "shape")


@dataclass
class ObservedState:
    """Where the strip is, as the vision layer reports it (plane frame, SI units).

    stage 1: ``gripper`` = (x, y, z, yaw) of the gripper in the tray frame;
    stage 2: ``phi0, k, Ltilde`` with the tip at ``base``;
    stage 3: ``l, k, Ltilde`` with the tip at ``base``.
    ``base`` = (x, y, phi0) of the tip; None keeps the job's target.
    ``q`` = the arm's joint angles now, when known: the re-plan then starts on that arm branch
    and its first node lies within a joint step of it.
    """

    stage: int
    k: float = 0.0
    Ltilde: float = 0.0
    phi0: float = math.pi / 2
    l: float = 0.0
    gripper: tuple | None = None
    base: tuple | None = None
    q: tuple | None = None

    def __post_init__(self):
        if self.stage not in (1, 2, 3):
            raise ValueError(f"ObservedState.stage must be 1, 2 or 3, got {self.stage!r}")
        if self.stage == 1 and (self.gripper is None or len(self.gripper) != 4):
            raise ValueError("ObservedState: stage 1 needs gripper = (x, y, z, yaw) in the tray frame")
        if self.stage in (2, 3) and not (0.0 < self.k < 1.0 and self.Ltilde > 0.0):
            raise ValueError(f"ObservedState: stage {self.stage} needs 0 < k < 1 and Ltilde > 0")

    @classmethod
    def from_node(cls, node: PlanNode) -> ObservedState:
        if node.stage == 1:
            g = node.frame
            gx = node.gripper[0]
            return cls(stage=1, gripper=(g[0] + gx * math.cos(g[3]), g[1] + gx * math.sin(g[3]),
                                         g[2] + node.gripper[1], g[3]))
        return cls(stage=node.stage, k=node.k, Ltilde=node.Ltilde, phi0=node.base[2], l=node.l,
                   base=tuple(node.base))


@dataclass
class Plan:
    job: Job
    nodes: list[PlanNode]
    direction: str
    meta: dict = field(default_factory=dict)

    def stage_nodes(self, stage: int) -> list[PlanNode]:
        return [n for n in self.nodes if n.stage == stage]

    def to_json(self) -> dict:
        j = job_to_dict(self.job)
        return {
            "dlo": j["dlo"], "surface": j["surface"], "plane": j["plane"], "direction": self.direction,
            "nodes": [n.to_json() for n in self.nodes], "job": j, "meta": _plain(self.meta),
        }

    @classmethod
    def from_json(cls, doc: dict, source: str = "plan") -> Plan:
        if not isinstance(doc, dict):
            raise ConfigError(f"{source}: top level must be an object")
        for key in ("dlo", "surface", "plane", "direction", "nodes"):
            if key not in doc:
                raise ConfigError(f"{source}: {key}: missing (fix: write the plan with 'dlo-cell plan --json')")
        if doc["direction"] not in ("right", "left"):
            raise ConfigError(f"{source}: direction: must be right|left, got {doc['direction']!r}")
        jd = doc.get("job")
        if jd is None:   # a plan from another tool: rebuild a job from the top-level keys
            n0 = doc["nodes"][0] if doc["nodes"] else None
            g = (n0 or {}).get("gripper", [0.0, doc["dlo"].get("length", 0.2)])
            jd = {"dlo": doc["dlo"], "surface": doc["surface"], "plane": doc["plane"],
                  "start": {"x": doc["plane"].get("x", 0.0), "y": doc["plane"].get("y", 0.0),
                            "z": doc["plane"].get("z", 0.0) + float(g[1])},
                  "target": {"x": float((n0 or {}).get("base", [0.0])[0]), "direction": doc["direction"]}}
        job = job_from_dict(jd, source)
        if not isinstance(doc["nodes"], list):
            raise ConfigError(f"{source}: nodes: must be a list")
        nodes = []
        for i, nd in enumerate(doc["nodes"]):
            if not isinstance(nd, dict):
                raise ConfigError(f"{source}: nodes[{i}]: must be an object")
            for key in NODE_KEYS:
                if key not in nd:
                    raise ConfigError(f"{source}: nodes[{i}].{key}: missing")
            try:
                node = PlanNode.from_json(nd)
            except (TypeError, ValueError) as e:
                raise ConfigError(f"{source}: nodes[{i}]: {e}") from None
            if node.shape.shape != (N_SHAPE, 3):
                raise ConfigError(f"{source}: nodes[{i}].shape: must be {N_SHAPE} x 3, got {node.shape.shape}")
            nodes.append(node)
        return cls(job=job, nodes=nodes, direction=doc["direction"], meta=dict(doc.get("meta") or {}))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> Plan:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: no such file (fix: give a plan JSON written by 'dlo-cell plan --json')")
        try:
            doc = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"{p}: not valid JSON ({e})") from None
        return cls.from_json(doc, str(p))


def _plain(v):
    """JSON-safe copy of meta (numpy scalars/arrays to Python)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v
