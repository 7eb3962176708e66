"""core.microfacet against an independent 2-D integration and closed limits."""
import numpy as np
import pytest

from core.microfacet import fresnel_dielectric, principled_diffuse_weight, specular_albedo


def albedo_2d(roughness, eta, n=300):
    """GGX + Smith + exact Fresnel, view along +Z, integrated over (theta, phi) of
    the light with scipy-free midpoint sums written independently of the module."""
    alpha2 = roughness ** 4
    th = (np.arange(n) + 0.5) / n * np.pi / 2
    ph = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    t, p = np.meshgrid(th, ph, indexing="ij")
    light = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
    half = light + np.array([0, 0, 1.0])
    half /= np.linalg.norm(half, axis=-1, keepdims=True)
    d = alpha2 / (np.pi * (half[..., 2] ** 2 * (alpha2 - 1) + 1) ** 2)
    tan2 = np.tan(t) ** 2
    g = 1 / (1 + (-1 + np.sqrt(1 + alpha2 * tan2)) / 2)
    c = half[..., 2]
    gg = np.sqrt(eta ** 2 - 1 + c ** 2)
    f = 0.5 * ((gg - c) / (gg + c)) ** 2 * (1 + ((c * (gg + c) - 1) / (c * (gg - c) + 1)) ** 2)
    dw = np.sin(t) * (np.pi / 2 / n) * (np.pi / n)
    return float(np.sum(f * d * g / 4 * dw))


@pytest.mark.parametrize("roughness", [0.2, 0.5, 0.8, 1.0])
@pytest.mark.parametrize("ior", [1.33, 1.5, 2.0])
def test_albedo_matches_2d_integration(roughness, ior):
    assert specular_albedo(roughness, ior) == pytest.approx(albedo_2d(roughness, ior), abs=2e-4)


def test_limits():
    f0 = ((1.5 - 1) / (1.5 + 1)) ** 2
    assert fresnel_dielectric(1.0, 1.5) == pytest.approx(f0, rel=1e-12)
    assert specular_albedo(0.0, 1.5) == pytest.approx(f0)            # a mirror
    assert specular_albedo(0.06, 1.5) == pytest.approx(f0, rel=2e-3)  # nearly one
    assert specular_albedo(0.5, 1.0) == 0.0                            # no interface
    assert principled_diffuse_weight(specular_ior_level=0.0) == 1.0
    assert principled_diffuse_weight(metallic=1.0) == 0.0
    assert principled_diffuse_weight(transmission=1.0) == 0.0


def test_measured_cycles_colour_pass_values():
    # Cycles 5.3 DIFFUSE COLOR of a Principled BSDF, Base Color 1, IOR 1.5, measured
    # by tests/test_cycles_reference.py's probe: 0.960, 0.9626, 0.986 at roughness 0.1, 0.5, 1.
    for r, measured in ((0.1, 0.960), (0.5, 0.9626), (1.0, 0.986)):
        assert principled_diffuse_weight(roughness=r) == pytest.approx(measured, abs=1.5e-3)
