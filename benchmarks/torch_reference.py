"""The thesis's PyTorch SNGP forward pass, rebuilt for timing only (not imported by jmbrl).

Run it with a Python that has PyTorch (not a jmbrl dependency: a CPU build in its own
virtual environment is enough), usually through ``python -m benchmarks.bench_models
--torch-python PATH``, which times both models in one run on the same machine::

    python benchmarks/torch_reference.py --points 14000 --reps 30 --threads 2

It prints one JSON line: the seconds of each timed predictive call (mean and covariance of
``--points`` inputs) and of each training epoch (10 000 samples, batch 2000, Adam on the
per-batch negative ELBO), and their medians.

The architecture is the original's, as documented in ``docs/original-implementation.md``:

- feature network: ``len(hidden)`` linear layers (the first from the input), each wrapped in
  ``torch.nn.utils.parametrizations.spectral_norm`` and mapping ``z -> W z + b +
  LeakyReLU(W z + b)`` (slope 0.01);
- random Fourier features ``[cos(h Omega), sin(h Omega)]`` with a fixed ``Omega [h, D/2]``;
- the matrix-normal head: ``mean = phi^T M``, ``cov = (1 + phi^T S phi) Sigma_eps`` with
  ``S = L L^T``, computed here as ``|L^T phi|^2`` (the cheaper of the two equal forms);
- the ELBO as in the original (a sum over the minibatch plus the full KL).

So "5 x 128" means five weight matrices here, where jmbrl's ``SNGP(hidden=(128,) * 5)`` has an
input projection plus five residual layers (six). ``bench_models`` therefore also times
jmbrl's model with the same number of matrices (``hidden=(128,) * 4``).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import torch
from torch import nn


class OriginalSNGP(nn.Module):
    def __init__(self, d_in: int, d_out: int, hidden: list[int], num_features: int):
        super().__init__()
        sn = nn.utils.parametrizations.spectral_norm
        widths = [d_in, *hidden]
        self.layers = nn.ModuleList(
            [sn(nn.Linear(widths[i], widths[i + 1])) for i in range(len(hidden))]
        )
        self.register_buffer("omega", torch.randn(hidden[-1], num_features // 2))
        self.mean = nn.Parameter(torch.zeros(num_features, d_out))
        self.chol_raw = nn.Parameter(torch.eye(num_features))
        self.noise_std = nn.Parameter(1e-2 * torch.ones(d_out))
        self.num_features = num_features

    def features(self, x):
        for layer in self.layers:
            z = layer(x)
            x = z + nn.functional.leaky_relu(z, 0.01)
        proj = x @ self.omega
        return torch.cat([torch.cos(proj), torch.sin(proj)], dim=-1)

    def chol(self):
        raw = self.chol_raw
        return torch.tril(raw, -1) + torch.diag(nn.functional.softplus(torch.diagonal(raw)))

    def forward(self, x):
        phi = self.features(x)
        mean = phi @ self.mean
        lphi = phi @ self.chol()
        scale = 1.0 + (lphi * lphi).sum(-1)
        cov = scale[:, None, None] * torch.diag(self.noise_std**2)
        return mean, cov

    def loss(self, x, y):
        phi = self.features(x)
        n, d_y = y.shape
        chol = self.chol()
        var = self.noise_std**2
        resid = y - phi @ self.mean
        prior = 1.0 + 1e-3
        ell = (
            -0.5 * n * d_y * math.log(2 * math.pi)
            - 0.5 * n * torch.log(var).sum()
            - 0.5 * (resid**2 / var).sum()
            - 0.5 * d_y * ((phi @ chol) ** 2).sum()
        )
        D = self.num_features
        kl = 0.5 * (
            d_y * (chol**2).sum() / prior
            + (self.mean**2 / var).sum() / prior
            - D * d_y
            - d_y * 2.0 * torch.log(torch.diagonal(chol)).sum()
            + D * d_y * math.log(prior)
        )
        return -(ell - kl)


def _time(fn, reps: int) -> list[float]:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", type=int, default=14_000)
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--layers", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = OriginalSNGP(4, 2, [128] * args.layers, 256)

    model.eval()
    x = torch.randn(args.points, 4)
    with torch.no_grad():
        predict = _time(lambda: model(x), args.reps)

    model.train()
    n, batch = 10_000, 2000
    xs = torch.randn(n, 4)
    ys = torch.sin(xs[:, :2]) + 0.01 * torch.randn(n, 2)
    opt = torch.optim.Adam(model.parameters(), lr=5e-4)

    def epoch():
        perm = torch.randperm(n)
        for i in range(n // batch):
            idx = perm[i * batch : (i + 1) * batch]
            opt.zero_grad()
            model.loss(xs[idx], ys[idx]).backward()
            opt.step()

    epochs = _time(epoch, max(3, args.reps // 3))
    print(
        json.dumps(
            {
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "layers": args.layers,
                "points": args.points,
                "predict_s": statistics.median(predict),
                "epoch_s": statistics.median(epochs),
                "predict_times": predict,
                "epoch_times": epochs,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
