"""Fit the polynomial of solver._kernels._atan2 (run once; prints the coefficients).

atan(t) = t + t z P(z), z = t^2, for |t| <= tan(pi/8), P of degree 11 by
Chebyshev interpolation in 50-digit arithmetic (mpmath). Reports the worst
relative error of the float64 evaluation against mpmath.
"""

import mpmath as mp
import numpy as np

mp.mp.dps = 50
ZMAX = mp.tan(mp.pi / 8) ** 2
DEG = 11


def f(z):
    if z == 0:
        return mp.mpf(-1) / 3
    s = mp.sqrt(z)
    return (mp.atan(s) / s - 1) / z


def main():
    # Chebyshev nodes on [0, ZMAX], interpolate, convert to monomial coefficients in z
    n = DEG + 1
    nodes = [ZMAX / 2 * (1 + mp.cos(mp.pi * (k + mp.mpf(1) / 2) / n)) for k in range(n)]
    vals = [f(z) for z in nodes]
    a = mp.matrix([[z**j for j in range(n)] for z in nodes])
    c = mp.lu_solve(a, mp.matrix(vals))
    coef = [float(c[j]) for j in range(n)]
    print(f"coefficients (z^0 .. z^{DEG}):")
    for v in coef:
        print(f"    {v!r},")
    # check the float64 evaluation
    worst = 0.0
    for t in np.linspace(-float(mp.tan(mp.pi / 8)), float(mp.tan(mp.pi / 8)), 20001):
        if t == 0:
            continue
        z = t * t
        p = 0.0
        for v in reversed(coef):
            p = p * z + v
        got = t + t * z * p
        ref = mp.atan(mp.mpf(t))
        worst = max(worst, abs(float((got - ref) / ref)))
    print("worst relative error:", worst)


if __name__ == "__main__":
    main()
