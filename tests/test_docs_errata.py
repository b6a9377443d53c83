"""The checks behind docs/errata.md, and that every docs/ section the code cites exists."""

from __future__ import annotations

import math
import pathlib
import re

import numpy as np
import pytest

from tetraloc.solver import direction_vector, regular_tetrahedron

ROOT = pathlib.Path(__file__).resolve().parents[1]
G = regular_tetrahedron(0.5)
S = G.centred_m
R = G.circumradius_m
L = G.edge_m
FACE = S[:3]
FACE_CENTRE = FACE.mean(axis=0)
RF = 2.0 * math.sqrt(2.0) * R / 3.0
#: Round-off of a few operations on lengths of order R, relative.
TOL = 1e-12


def far_directions(n: int = 200, seed: int = 1) -> np.ndarray:
    u = np.random.default_rng(seed).normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1)[:, None]


def test_errata_1_triangle_circumradius():
    """R_f = l / sqrt(3) (no stray factor l), and the paper's Eq. 2, 3 R_f^2 = l^2."""
    d = np.linalg.norm(FACE - FACE_CENTRE, axis=1)
    assert np.allclose(d, L / math.sqrt(3.0), rtol=TOL, atol=0)
    assert np.allclose(d, RF, rtol=TOL, atol=0)
    assert math.isclose(3.0 * d[0] ** 2, L**2, rel_tol=TOL)


def test_errata_2_vertex_vectors_and_eq3():
    """r_b, r_c have py and pz components; Eq. 3 sum |P - s_k|^2 = 4 x^2 + 4 R^2 holds."""
    rng = np.random.default_rng(2)
    s2, s6 = math.sqrt(2.0), math.sqrt(6.0)
    for p in rng.normal(scale=5.0, size=(20, 3)):
        px, py, pz = p
        rb = np.array([px - s6 * R / 3, py + s2 * R / 3, pz + R / 3])
        rc = np.array([px + s6 * R / 3, py + s2 * R / 3, pz + R / 3])
        assert np.allclose(rb, p - S[1], rtol=0, atol=TOL * 10)
        assert np.allclose(rc, p - S[2], rtol=0, atol=TOL * 10)
        total = float(np.sum(np.sum((p - S) ** 2, axis=1)))
        assert math.isclose(total, 4.0 * p @ p + 4.0 * R**2, rel_tol=TOL)


def _face_values(u: np.ndarray) -> tuple[np.ndarray, float]:
    """Paper 4.1.3 steps 1-3 and Eq. 12-13 on face abc for a far source: (q, S)."""
    f = -(FACE @ u)
    f = f - f.min()
    f = f - f.mean()
    n = np.ones(3) / math.sqrt(3.0)
    q = f - (f @ n) * n
    scale = math.sqrt(1.5 * RF**2) / float(np.linalg.norm(q))
    return scale * q, scale


def test_errata_3_bearing_reading():
    """az = phi_k +- arccos(-q_k / R_f): the reading gives |az - phi_k| at every vertex."""
    w = FACE - FACE_CENTRE
    phi = np.arctan2(w[:, 1], w[:, 0])
    for u in far_directions():
        if abs(u[2]) > 0.99:
            continue  # no bearing straight above or below the face
        q, _ = _face_values(u)
        az = math.atan2(u[1], u[0])
        want = np.abs((az - phi + math.pi) % (2 * math.pi) - math.pi)
        got = np.arccos(np.clip(-q / RF, -1.0, 1.0))
        assert np.allclose(got, want, rtol=0, atol=1e-6)


def test_errata_4_eq14_angle_to_face_plane():
    """theta = arccos(1 / S) is the true angle to the face plane; 1.5 / S often has no arccos."""
    no_angle = 0
    for u in far_directions():
        q, scale = _face_values(u)
        assert scale >= 1.0 - TOL  # S < 1 only in the near field
        theta = math.acos(min(1.0, 1.0 / scale))
        true = abs(math.asin(u[2]))  # face abc is horizontal
        assert math.isclose(theta, true, abs_tol=1e-6)
        no_angle += 1.5 / scale > 1.0
    assert no_angle > 0


def test_note_vertex_reading_sign():
    """e_k = arcsin(-r'_k / R) is positive towards vertex k (a source above d reads +90 deg)."""
    u = direction_vector(0.3, 1.2)
    r = -(S @ u)
    rp = r - r.mean()
    e = np.arcsin(np.clip(-rp / R, -1.0, 1.0))
    assert np.allclose(e, np.pi / 2 - np.arccos(S @ u / R), rtol=0, atol=1e-9)
    straight_up = -(S @ np.array([0.0, 0.0, 1.0]))
    assert math.isclose(math.asin(-(straight_up[3] - straight_up.mean()) / R), math.pi / 2)


def test_far_field_consistency_identity():
    """sum_k r'_k^2 = 4 R^2 / 3 for every far source (docs/method.md section 7.1)."""
    for u in far_directions():
        r = -(S @ u)
        rp = r - r.mean()
        assert math.isclose(float(rp @ rp), 4.0 * R**2 / 3.0, rel_tol=TOL)


_CITE = re.compile(r"docs/([a-z-]+\.md) sections? ([0-9]+(?:\.[0-9]+)?)")
_SOURCES = [p for d in ("solver", "dsp", "pipelines", "tetraloc", "benchmarks", "tests", "data", "docs")
            for p in (ROOT / d).rglob("*") if p.suffix in (".py", ".md")]
_SOURCES += [ROOT / "README.md"]


def _sections(page: pathlib.Path) -> set[str]:
    return set(re.findall(r"^#+ ([0-9]+(?:\.[0-9]+)?)\.? ", page.read_text(encoding="utf-8"), re.M))


@pytest.mark.parametrize("path", _SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_cited_docs_sections_exist(path: pathlib.Path):
    text = path.read_text(encoding="utf-8")
    for page, section in _CITE.findall(text):
        target = ROOT / "docs" / page
        assert target.exists(), f"{path.relative_to(ROOT)} cites docs/{page}, which does not exist"
        assert section in _sections(target), (
            f"{path.relative_to(ROOT)} cites docs/{page} section {section}; the page has "
            f"{sorted(_sections(target))}"
        )
