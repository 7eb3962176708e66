"""Pure-numpy numerics of PRT Lighting. Nothing in this package imports bpy.

Conventions used by every module (see README "Conventions"):

* Directions are unit vectors in Blender world space, +Z up.
* Real orthonormal spherical harmonics with the Condon-Shortley phase
  (the convention of Sloan and of google/spherical-harmonics):
  Y_1^-1 = -c*y, Y_1^0 = c*z, Y_1^1 = -c*x with c = sqrt(3/(4 pi)).
  Coefficient index i = l*(l+1) + m; "order" L means bands 0..L-1, L*L coefficients.
* Lighting coefficients have shape (L*L, 3) (RGB); transfer vectors (V, L*L).
* A transfer vector T_i = integral V(w) max(N.w, 0) Y_i(w) dw, so the exitant
  diffuse value is albedo * (T . L) / pi, which is what Cycles' Diffuse bake gives.

Modules, one idea each:
  sh               real SH basis to any order
  rotation         SH rotation matrices (block-diagonal per band)
  hdri             reading and writing EXR files, sanitising texels
  projection       equirectangular / mirror-ball maps -> SH coefficients
  dering           windowing against ringing
  sampling         cosine-weighted low-discrepancy hemisphere directions
  transfer         unshadowed (analytic) and shadowed (ray-traced) transfer vectors
  adaptive         the exact open-hemisphere bound and adaptive rays per vertex
  interreflection  Sloan's iterative bounces as a sparse gather
  sun              compact bright suns out of a map, and the residual
  microfacet       the diffuse weight of a Principled BSDF (its specular layer's share)
  relight          transfer . lighting -> colours
  error            rel_rmse and the bake's replicate error estimate
"""
