# The 1000x1000 scan of benches/process.rs for benches/ab/ab.sh.
# The 1000x1000 case of benches/process.rs (same formula and xorshift jitter).
import math, sys
nu = nv = 1000; h = 0.01
M = (1 << 64) - 1
seed = 0x9E3779B97F4A7C15
def rnd():
    global seed
    seed ^= (seed << 13) & M; seed ^= seed >> 7; seed ^= (seed << 17) & M
    return (seed >> 11) / float(1 << 53) - 0.5
lx, ly = nu * h, nv * h
out = ["i,j,x,y,z"]
for i in range(nu):
    for j in range(nv):
        x = i * h + 0.1 * h * rnd(); y = j * h + 0.1 * h * rnd()
        u, v = x / lx, y / ly
        form = 0.2 * lx * (u - 0.5) ** 2 - 0.15 * ly * (v - 0.4) ** 2 + 0.05 * lx * math.sin(3 * u) * v
        tex = 0.002 * math.sin(2 * math.pi * x / 0.5) + 0.001 * rnd()
        out.append(f"{i},{j},{x!r},{y!r},{form + tex!r}")
open(sys.argv[1], "w").write("\n".join(out) + "\n")
