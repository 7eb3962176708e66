import numpy as np
from .sh import check_order, eval_sh, band_of
from .sampling import normalize_normals

def clamped_cosine_zonal(order):
    order = int(order)
    a = np.zeros(order)
    a[0] = np.pi
    if order > 1: a[1] = 2*np.pi/3
    c = 1.0
    for l in range(2, order, 2):
        c *= (l - 1.0) / l
        a[l] = 2*np.pi*(-1)**(l//2+1)*c/((l+2.0)*(l-1.0))
    return a

def unshadowed_transfer(normals, order):
    order = check_order(order)
    unit, valid = normalize_normals(normals)
    t = eval_sh(unit, order) * clamped_cosine_zonal(order)[band_of(order)]
    t[~valid] = 0
    return t
