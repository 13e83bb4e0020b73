"""The release's SuperPoint in torch (VGG16 `features` up to x3, both heads, BN after the
ReLU), timed on a 480 x 640 frame like `cargo bench -p airloc-model --bench superpoint`:
the whole frame with and without the dense descriptor map, then each layer, best of runs.
Random weights: the time does not depend on them. `python superpoint_torch.py [threads]`
(2 by default); needs only `pip install torch`."""
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
torch.manual_seed(0)
DIMS = [64, 64, 128, 128, 256, 256, 256]
VGG_INDEX = [0, 2, 5, 7, 10, 12, 14]
POOL_AFTER = {1, 3, 6}
convs, d = [], 3
for o in DIMS:
    convs.append(nn.Conv2d(d, o, 3, padding=1))
    d = o
pa, pb = nn.Conv2d(256, 256, 3, padding=1), nn.Conv2d(256, 65, 1)
da, db = nn.Conv2d(256, 256, 3, padding=1), nn.Conv2d(256, 256, 1)
bn_pa, bn_pb, bn_da, bn_db = (nn.BatchNorm2d(n).eval() for n in (256, 65, 256, 256))


def frame(x, dense):
    for i, c in enumerate(convs):
        x = F.relu(c(x))
        if i in POOL_AFTER:
            x = F.max_pool2d(x, 2)
    semi = bn_pb(pb(bn_pa(F.relu(pa(x)))))
    desc = bn_db(db(bn_da(F.relu(da(x)))))
    prob = F.softmax(semi, 1)[:, :-1]
    if dense:
        desc = F.normalize(
            F.interpolate(desc, scale_factor=8, mode="bilinear", align_corners=False), dim=1
        )
    return prob, desc


def best_ms(f, runs=3):
    f()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t)
    return min(times) * 1e3, out


with torch.no_grad():
    x = torch.rand(1, 3, 480, 640)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print("frame with the dense map (the release): %.1f ms" % best_ms(lambda: frame(x, True), 5)[0])
    print("frame without the dense map: %.1f ms" % best_ms(lambda: frame(x, False), 5)[0])
    print("| layer | input | GFLOP | torch ms | GFLOP/s |")
    print("|---|---|---|---|---|")
    total = 0.0
    for i, c in enumerate(convs):
        pool = i in POOL_AFTER
        _, ci, h, w = x.shape

        def layer():
            y = F.relu(c(x))
            return F.max_pool2d(y, 2) if pool else y

        ms, y = best_ms(layer)
        gflop = 2 * c.out_channels * ci * 9 * h * w / 1e9
        name = "vgg %d%s" % (VGG_INDEX[i], " + pool" if pool else "")
        print(f"| {name} | {ci} x {h} x {w} | {gflop:.2f} | {ms:.1f} | {gflop / ms * 1e3:.0f} |")
        total += ms
        x = y
    _, ci, h, w = x.shape
    ms, (a, r) = best_ms(lambda: (bn_pa(F.relu(pa(x))), bn_da(F.relu(da(x)))))
    gflop = 2 * 2 * 256 * ci * 9 * h * w / 1e9
    print(f"| convPa, convDa 3 x 3 (+ bnPa, bnDa) | {ci} x {h} x {w} | {gflop:.2f} | {ms:.1f} | {gflop / ms * 1e3:.0f} |")
    total += ms
    ms, _ = best_ms(lambda: (bn_pb(pb(a)), bn_db(db(r))))
    gflop = 2 * (65 + 256) * 256 * h * w / 1e9
    print(f"| convPb, convDb 1 x 1 (+ bnPb, bnDb) | 512 x {h} x {w} | {gflop:.2f} | {ms:.1f} | {gflop / ms * 1e3:.0f} |")
    total += ms
    print(f"| network | | | {total:.1f} | |")
