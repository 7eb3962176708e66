"""How much light a dielectric specular layer takes from the diffuse layer under it.

Cycles' Principled BSDF weights its diffuse closure by 1 - E_spec, where E_spec
is the directional albedo of the GGX specular layer (Smith shadowing, exact
dielectric Fresnel). A Diffuse bake views the surface along its normal, so the
relevant value is E_spec at normal incidence. Measured Cycles COLOR passes
(0.960, 0.9626, 0.986 at roughness 0.1, 0.5, 1, IOR 1.5) agree with this
single-scattering integral to 0.1%.
"""
import numpy as np


def fresnel_dielectric(cos_i, eta):
    """Unpolarised Fresnel reflectance of a dielectric interface (eta = n2/n1 >= 1)."""
    c = np.abs(np.asarray(cos_i, dtype=np.float64))
    g = np.sqrt(np.maximum(eta * eta - 1.0 + c * c, 0.0))
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def ior_from_f0(f0):
    s = np.sqrt(np.clip(f0, 0.0, 0.999999))
    return (1.0 + s) / (1.0 - s)


def specular_albedo(roughness, ior, n_theta=8192):
    """E_spec at normal incidence of a GGX dielectric layer, alpha = roughness^2.

    With the view along the normal the integrand depends on the light's polar
    angle only (h lies halfway, at theta/2), so this is a 1-D midpoint rule,
    converged to 1e-5 at n_theta = 8192 for roughness >= 0.05; smoother
    surfaces use the Fresnel value at normal incidence (a mirror).
    """
    eta = float(ior)
    if eta <= 1.0:
        return 0.0
    r = float(np.clip(roughness, 0.0, 1.0))
    if r < 0.05:
        return float(fresnel_dielectric(1.0, eta))
    a2 = (r * r) ** 2
    th = (np.arange(n_theta) + 0.5) * (0.5 * np.pi / n_theta)
    cos_l = np.cos(th)
    sin_l = np.sin(th)
    # view along the normal: h is halfway between l and +Z; only theta matters.
    cos_h = np.cos(th / 2.0)
    d = a2 / (np.pi * (cos_h * cos_h * (a2 - 1.0) + 1.0) ** 2)
    lam_l = (-1.0 + np.sqrt(1.0 + a2 * (sin_l / cos_l) ** 2)) / 2.0
    g = 1.0 / (1.0 + lam_l)
    f = fresnel_dielectric(cos_h, eta)
    integrand = f * d * g / 4.0 * sin_l          # f_spec * cos_l * sin_l, cos_v = 1
    return float(np.sum(integrand) * (0.5 * np.pi / n_theta) * 2.0 * np.pi)


def principled_diffuse_weight(roughness=0.5, ior=1.5, specular_ior_level=0.5, metallic=0.0,
                              transmission=0.0):
    """Weight of the Principled BSDF's diffuse closure relative to Base Color."""
    eta = float(ior)
    if specular_ior_level != 0.5 and eta > 1.0:
        f0 = ((eta - 1.0) / (eta + 1.0)) ** 2 * 2.0 * float(specular_ior_level)
        eta = float(ior_from_f0(f0)) if f0 > 0 else 1.0
    e = specular_albedo(roughness, eta)
    return (1.0 - float(metallic)) * (1.0 - float(transmission)) * (1.0 - e)
