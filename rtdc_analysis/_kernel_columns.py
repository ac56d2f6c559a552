"""Error codes and output columns of the contour kernels (the C ones of :mod:`._kernels` and the numba
fallback of :mod:`._contour_kernels`; the error codes are those of ``contour.ERRORS``)."""

OK, FEW_POINTS, NON_FINITE, ZERO_AREA, SELF_INTERSECTING, CROSSING = 0, 1, 2, 3, 4, 5
(C_AREA, C_PERIM, C_ARC_CV, C_CX, C_CY, C_MU20, C_MU02, C_MU11, C_VOL_ROT,
 C_H_AREA, C_H_PERIM, C_H_ARC_CV, C_H_CX, C_H_CY, C_H_MU20, C_H_MU02,
 C_VOLUME, C_D_EVEN, C_D_ODD, C_XMIN, C_XMAX, C_YMIN, C_YMAX, C_TURNING,
 C_INTEGER, C_NPTS) = range(26)
N_COLS = 26
