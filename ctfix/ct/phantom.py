"""A deterministic synthetic head CT whose bone surfaces are known analytically.

The skull is a shell between two star-shaped surfaces about the head centre: the outer
table ``r_outer(u)`` (an egg-shaped ellipsoid with low-order bumps: flatter forehead,
occipital bulge, parietal bosses) and the inner table ``r_inner(u) = r_outer(u) - t(u)``
with a thickness ``t`` from about 3 mm (temporal squama) to 8 mm (occiput). Cortical
tables are ~1200-1800 HU, the diploe between them ~300-700 HU, brain 35 HU, scalp
40 HU, air -1000 HU. Edges are blurred by the scanner point-spread function and by the
voxel's partial volume along the edge normal, then Gaussian noise is added.

Because both surfaces are explicit functions of direction, :func:`true_surface_mesh`
returns them as finely tessellated meshes, so any mesh from the CT chain can be scored
against the ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from ctfix.volume import Volume


@dataclass(frozen=True)
class PhantomParams:
    """Generator parameters; the defaults make the bundled ``data/phantom_head.nii.gz``.

    Attributes
    ----------
    shape_ijk : tuple of int
        Voxel counts along i, j, k (columns, rows, slices).
    spacing_mm : tuple of float
        Voxel size along i, j, k.
    center_lps_mm : tuple of float
        Head centre in LPS mm.
    rotation_deg : tuple of float
        Scanner grid rotation about L, P, S (applied in that order), making the
        direction matrix non-identity as on a tilted patient.
    scale : float
        Head size factor (1.0 is a small adult skull, 130 x 160 x 100 mm;
        the bundled phantom is 0.8, a child's, to stay small on disk).
    blur_mm : float
        Standard deviation of the Gaussian point-spread function.
    noise_hu : float
        Standard deviation of the additive Gaussian noise.
    seed : int
        Noise seed; the same parameters always give the same volume.
    """

    shape_ijk: tuple[int, int, int] = (120, 142, 68)
    spacing_mm: tuple[float, float, float] = (1.0, 1.0, 1.5)
    center_lps_mm: tuple[float, float, float] = (4.0, -12.0, 35.0)
    rotation_deg: tuple[float, float, float] = (4.0, -3.0, 7.0)
    scale: float = 0.8
    blur_mm: float = 0.35
    noise_hu: float = 20.0
    seed: int = 7


AIR_HU, SCALP_HU, BRAIN_HU = -1000.0, 40.0, 35.0
SCALP_MM = 5.0


def _rotation(deg: tuple[float, float, float]) -> np.ndarray:
    ax, ay, az = np.deg2rad(deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def phantom_affine(params: PhantomParams) -> np.ndarray:
    """Index-to-LPS affine of the phantom grid, centred on the head."""
    rot = _rotation(params.rotation_deg)
    affine = np.eye(4)
    affine[:3, :3] = rot * np.asarray(params.spacing_mm)
    half_ijk = (np.asarray(params.shape_ijk) - 1) / 2.0
    affine[:3, 3] = np.asarray(params.center_lps_mm) - affine[:3, :3] @ half_ijk
    return affine


def outer_radius_mm(u: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Outer table radius along unit directions ``u`` (..., 3) in LPS from the head centre.

    L-R half-width 65 mm, A-P 80 mm, 58 mm up to the vertex and 42 mm down to the
    stylised skull base; the two halves meet with a continuous tangent plane.
    """
    x, y, z = u[..., 0], u[..., 1], u[..., 2]
    c = np.where(z > 0, 58.0, 42.0)
    r = 1.0 / np.sqrt((x / 65.0) ** 2 + (y / 80.0) ** 2 + (z / c) ** 2)
    # Occipital bulge (+P), flatter forehead (-P), parietal bosses (lateral, up).
    bumps = (
        0.035 * np.exp(-((y - 0.8) ** 2 + (z - 0.2) ** 2) / 0.15)
        - 0.03 * np.exp(-((y + 0.85) ** 2 + (z - 0.25) ** 2) / 0.1)
        + 0.025 * np.exp(-((np.abs(x) - 0.7) ** 2 + (z - 0.55) ** 2) / 0.08)
    )
    return scale * r * (1.0 + bumps)


def thickness_mm(u: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Skull thickness along ``u``: thin temporal squama, thick occiput and vertex."""
    x, y, z = u[..., 0], u[..., 1], u[..., 2]
    t = (
        5.5
        + 2.0 * np.exp(-((y - 0.9) ** 2 + z**2) / 0.2)
        + 1.0 * z
        - 2.5 * np.exp(-((np.abs(x) - 0.95) ** 2 + (z + 0.1) ** 2) / 0.06)
    )
    return scale * np.clip(t, 3.0, 9.0)


def _bone_hu(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y, z = u[..., 0], u[..., 1], u[..., 2]
    cortical = 1500.0 + 250.0 * np.sin(3.0 * x + 1.0) * np.cos(2.0 * y - 0.5) + 50.0 * z
    diploe = 500.0 + 180.0 * np.sin(2.0 * y + 3.0 * z)
    return cortical, diploe


def _inside(radius: np.ndarray, rho: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Blurred indicator of lying inside the star-shaped surface ``radius(u)``."""
    return ndtr((radius - rho) / sigma)


def synthesize(params: PhantomParams = PhantomParams()) -> Volume:
    """Generate the phantom CT.

    Parameters
    ----------
    params : PhantomParams
        Geometry, blur, noise and seed.

    Returns
    -------
    Volume
        int16 HU ``[z, y, x]`` with its affine; ``meta["phantom"]`` holds the parameters.
    """
    affine = phantom_affine(params)
    ni, nj, nk = params.shape_ijk
    center = np.asarray(params.center_lps_mm)
    rng = np.random.default_rng(params.seed)
    hu = np.empty((nk, nj, ni), dtype=np.int16)
    jj, ii = np.meshgrid(np.arange(nj, dtype=np.float64), np.arange(ni, dtype=np.float64), indexing="ij")
    for k in range(nk):
        # Slice by slice keeps the float temporaries to one slice, even for 512^2 x 300 grids.
        ijk = np.stack([ii, jj, np.full_like(ii, k)], axis=-1)
        rel = ijk @ affine[:3, :3].T + affine[:3, 3] - center
        rho = np.linalg.norm(rel, axis=-1)
        u = rel / np.maximum(rho, 1e-9)[..., None]
        r_out = outer_radius_mm(u, params.scale)
        t = thickness_mm(u, params.scale)
        r_in = r_out - t
        table = np.minimum(1.5 * params.scale, t / 3.0)
        # Edge width: PSF and the voxel's extent along the (radial) edge normal.
        vox_along = np.abs(u @ np.linalg.inv(affine[:3, :3]).T)
        width = 1.0 / np.maximum(np.linalg.norm(vox_along, axis=-1), 1e-9)
        sigma = np.sqrt(params.blur_mm**2 + (width**2) / 12.0)

        cortical, diploe = _bone_hu(u)
        s_scalp = _inside(r_out + SCALP_MM * params.scale, rho, sigma)
        s_out, s_in = _inside(r_out, rho, sigma), _inside(r_in, rho, sigma)
        s_dip = np.clip(_inside(r_out - table, rho, sigma) - _inside(r_in + table, rho, sigma), 0.0, 1.0)
        value = (
            AIR_HU
            + (SCALP_HU - AIR_HU) * s_scalp
            + (cortical - SCALP_HU) * s_out
            + (BRAIN_HU - cortical) * s_in
            + (diploe - cortical) * s_dip
        )
        value += rng.normal(0.0, params.noise_hu, size=value.shape)
        hu[k] = np.clip(np.rint(value), -1024, 3071)
    meta = {"format": "phantom", "phantom": {k: v for k, v in params.__dict__.items()}, "warnings": []}
    return Volume(hu=hu, affine=affine, meta=meta)


def write_params(params: PhantomParams, path) -> None:
    """Record the generator parameters beside the phantom (JSON, atomically)."""
    import json
    from dataclasses import asdict

    from ctfix.atomic import atomic_file

    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps({"generator": "ctfix.ct.phantom.synthesize", **asdict(params)}, indent=2) + "\n")


def _icosphere_directions(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(sphere.vertices), np.asarray(sphere.faces)


def true_surface_mesh(params: PhantomParams = PhantomParams(), subdivisions: int = 6):
    """The analytic outer and inner bone surfaces as fine meshes in LPS mm.

    Parameters
    ----------
    params : PhantomParams
        The phantom whose surfaces to tessellate.
    subdivisions : int
        Icosphere subdivision level (6 gives 40,962 vertices per surface, chord error
        well below 0.01 mm on this skull).

    Returns
    -------
    tuple of ctfix.mesh.Mesh
        ``(outer, inner)``, each closed with outward normals.
    """
    from ctfix.mesh import Mesh

    u, faces = _icosphere_directions(subdivisions)
    center = np.asarray(params.center_lps_mm)
    r_out = outer_radius_mm(u, params.scale)
    r_in = r_out - thickness_mm(u, params.scale)
    outer = Mesh(center + u * r_out[:, None], faces)
    inner = Mesh(center + u * r_in[:, None], faces)
    return outer, inner
