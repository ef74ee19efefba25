"""The pose checker's report: its findings, the numbers behind them, and the fixes that repair them.

Made by :func:`atlas.data.check.check_scene` (and :func:`atlas.data.check.fix_scene`,
which fills ``applied``); written to ``check.json`` by ``python -m atlas.data.check``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

#: the ``fix=`` names, in the order the fixes are applied
FIXES = ("invert", "opengl", "rotation", "gravity", "scale")


@dataclass
class Finding:
    """One problem: ``code``, ``severity`` ("error" | "warning"), a readable ``message``, and the ``fix`` name (or None)."""

    code: str
    severity: str
    message: str
    fix: str | None = None


@dataclass
class CheckReport:
    """The checker's result for one scene; ``estimates`` holds the numbers behind the findings."""

    scene: str
    num_poses: int = 0
    num_valid: int = 0
    findings: list[Finding] = field(default_factory=list)
    estimates: dict[str, Any] = field(default_factory=dict)
    applied: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "error"]

    @property
    def ok(self) -> bool:
        """No error (warnings allowed)."""
        return not self.errors

    def codes(self) -> list[str]:
        return [f.code for f in self.findings]

    def fixable(self) -> list[str]:
        """The ``fix=`` names of the findings that have one (in the order fixes are applied)."""
        names = {f.fix for f in self.findings if f.fix}
        return [n for n in FIXES if n in names]

    def text(self) -> str:
        """The report as readable lines."""
        lines = [f"pose check of {self.scene}: {self.num_valid} of {self.num_poses} poses valid"]
        if self.applied:
            lines.append(f"  applied fixes: {', '.join(self.applied)}")
        lines += [f"  note: {n}" for n in self.notes]
        if not self.findings:
            lines.append("  ok: metric, Z-up, camera-to-world, OpenCV camera axes as far as can be told")
        for f in self.findings:
            how = f" [fixable: fix={f.fix}]" if f.fix else ""
            lines.append(f"  {f.severity}: {f.code}: {f.message}{how}")
        if self.fixable() and any(f.fix for f in self.errors):
            lines.append(f"  to repair: python -m atlas.data.check scene={self.scene} fix={','.join(self.fixable())}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {"scene": self.scene, "num_poses": self.num_poses, "num_valid": self.num_valid, "ok": self.ok,
                "applied": self.applied, "notes": self.notes, "findings": [asdict(f) for f in self.findings], "estimates": self.estimates}
