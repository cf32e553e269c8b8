"""Writes xsens_acc_x_50s.csv: allantools' overlapping Allan deviation of
the first 50 s of the Xsens accelerometer x column (tests/data/imu_tk_xsens),
the reference tests/allan.rs compares calc with.

Run from the repository root:
    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install allantools numpy
    /tmp/venv/bin/python tests/data/allan/make_reference.py
"""
import gzip

import allantools
import numpy as np

d = np.loadtxt(gzip.open("tests/data/imu_tk_xsens/xsens_acc.mat.gz"))
t = d[:, 0]
keep = t - t[0] < 50.0          # calc noise --to 50: times from the first sample
x = d[keep, 1]                  # column 2 of the file: acc x, raw counts
n = len(x)
rate = (n - 1) / (t[keep][-1] - t[keep][0])
ms = [1, 2, 3, 4, 7, 8, 16, 32, 64, 100, 128, 256, 512, 1000, 1024, 2000]
taus_out, adev, adeverr, ns = allantools.oadev(x, rate=rate, data_type="freq", taus=np.array(ms) / rate)
with open("tests/data/allan/xsens_acc_x_50s.csv", "w") as f:
    f.write("# allantools %s oadev(data_type='freq') of the first %d samples of xsens_acc.mat x at rate %r Hz\n"
            % (allantools.__version__, n, float(rate)))
    f.write("m,tau,adev,n\n")
    for m, tau, a, k in zip(ms, taus_out, adev, ns):
        f.write("%d,%r,%r,%d\n" % (m, float(tau), float(a), int(k)))
