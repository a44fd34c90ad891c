"""Garment specs: what the actor is re-dressed in and what the cloth is made of.

A sequence spec names its garment under `cloth:`::

    cloth:
      garment: tshirt                  # a built-in (`reclothe garments` lists them) ...
      # garment: {source: my_coat.obj, material: {color: [0.1, 0.2, 0.6]}}   # ... or a user mesh
      geometry: fitted                 # or truth (a synthetic sequence's true body and lights)

Units are SI throughout: metres, kilograms, seconds, newtons.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: The procedural garments generated from the body's rest pose, and the shirt newton ships.
BUILTIN_GARMENTS: dict[str, str] = {
    "tshirt": "short-sleeved T-shirt, hem at the hips, round neck (procedural, from the body's rest pose)",
    "longsleeve": "long-sleeved shirt, sleeves to the wrists (procedural)",
    "dress": "sleeveless dress flaring to the knees (procedural)",
    "newton-shirt": "the unisex shirt newton ships (unisex_shirt.usd, 6,436 vertices), placed on the body",
}


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Material(_Model):
    """The cloth's mechanics (for the simulator) and its look (for the renderer).

    Defaults are a mid-weight cotton jersey: 0.15 kg/m², a membrane stiffness that keeps
    stretch to a few percent under gravity, soft bending."""

    density: float = Field(default=0.15, gt=0, description="areal density [kg/m^2]")
    stretch_stiffness: float = Field(default=2.0e4, gt=0, description="membrane (StVK) stiffness, newton's tri_ke / tri_ka [N/m]")
    stretch_damping: float = Field(default=1.0e-6, ge=0, description="membrane damping, newton's tri_kd")
    bend_stiffness: float = Field(default=1.0e-3, ge=0, description="bending stiffness, newton's edge_ke [N m / rad]")
    bend_damping: float = Field(default=0.0, ge=0, description="bending damping, newton's edge_kd")
    friction: float = Field(default=0.4, ge=0, le=2, description="garment-body Coulomb friction coefficient")
    thickness: float = Field(default=0.008, gt=0, le=0.05, description="contact thickness: the gap the cloth keeps from the body [m]")
    color: tuple[float, float, float] = Field(default=(0.08, 0.22, 0.55), description="linear RGB albedo in [0, 1]")
    texture: str | None = Field(default=None, description="image file tiled over the garment's UVs (sRGB); overrides color")
    texture_scale: float = Field(default=4.0, gt=0, description="texture repeats per UV unit")
    sheen: float = Field(default=0.25, ge=0, le=1, description="strength of the grazing-angle fabric sheen lobe (0: Lambert only)")
    roughness: float = Field(default=0.6, gt=0, le=1, description="width of the sheen lobe (1: broad)")

    @field_validator("color")
    @classmethod
    def _unit(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(not 0.0 <= c <= 1.0 for c in v):
            raise ValueError(f"color must be linear RGB in [0, 1], got {v}")
        return v


class GarmentSpec(_Model):
    """A garment: a built-in name or a mesh file in the body's rest pose (OBJ, PLY, glTF, ...,
    anything trimesh reads; Z up, metres, front -Y like the body), and its material."""

    source: str = Field(default="tshirt", description=f"a built-in ({', '.join(BUILTIN_GARMENTS)}) or a mesh file path")
    material: Material = Material()
    ease: float = Field(default=0.012, ge=0.0, le=0.1, description="procedural garments: how far the cloth stands off the skin at rest [m]")

    @property
    def builtin(self) -> bool:
        return self.source in BUILTIN_GARMENTS


class ClothSpec(_Model):
    """How the cloth stage runs. `garment`: a built-in name or a GarmentSpec. `geometry`:
    `fitted` (the body and light stages' output, what footage has) or `truth` (a synthetic
    sequence's true body and lights: separates simulation errors from reconstruction's)."""

    garment: GarmentSpec = GarmentSpec()
    geometry: Literal["fitted", "truth"] = "fitted"
    settle_frames: int = Field(default=25, ge=1, le=500, description=(
        "frames to drape in the rest pose, then as many to blend into the pose of the frame a simulation window starts from"))
    window: int | None = Field(default=40, ge=2, description=(
        "frames each simulation window shows. Every window starts from the garment draped onto the body `preroll` frames "
        "before its first frame, so windows simulate in parallel and a pose edit re-simulates only the windows whose "
        "frames it changes, not the rest of the sequence (None: one simulation over the whole sequence, as in the thesis)"))
    preroll: int = Field(default=10, ge=0, description=(
        "frames a window simulates before the first frame it shows, so that the garment's swing has built up (not shown)"))
    overlap: int = Field(default=6, ge=0, description=(
        "frames over which a window hands over to the next: the first `overlap` frames of a window mix the two "
        "simulations, the later one's share rising linearly (0: a hard cut)"))

    @model_validator(mode="after")
    def _windows(self) -> "ClothSpec":
        if self.window is not None and self.overlap >= self.window:
            raise ValueError(f"cloth.overlap ({self.overlap} frames) must be shorter than cloth.window ({self.window} frames)")
        return self

    @field_validator("garment", mode="before")
    @classmethod
    def _name(cls, v: object) -> object:
        return {"source": v} if isinstance(v, str) else v
