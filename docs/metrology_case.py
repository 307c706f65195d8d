# 4 x 4 mm plane, h = 0.025 mm, 1 um correlated random texture (corr. ~0.1 mm,
# skewed by squaring part of it) + 2 um waviness of wavelength 3 mm; tilted.
import numpy as np, sys
n = 161; h = 0.025
rng = np.random.default_rng(7)
x = np.arange(n) * h
X, Y = np.meshgrid(x, x, indexing="ij")
w = rng.standard_normal((n, n))
k = np.fft.fftfreq(n, h)
KX, KY = np.meshgrid(k, k, indexing="ij")
g = np.exp(-(np.pi * 0.1) ** 2 * (KX**2 + KY**2))
t = np.real(np.fft.ifft2(np.fft.fft2(w) * g))
t = t / t.std()
t = t + 0.3 * (t**2 - 1)          # skewed
t = 0.001 * t / t.std()
z = t + 0.002 * np.sin(2 * np.pi * X / 3.0) + 0.01 * X - 0.02 * Y + 5.0
with open(sys.argv[1], "w") as f:
    f.write("i,j,x,y,z\n")
    for i in range(n):
        for j in range(n):
            f.write(f"{i},{j},{X[i,j]:.9f},{Y[i,j]:.9f},{z[i,j]:.9f}\n")
