import numpy as np, glob, sys
d = sys.argv[1]
its = []; est = []
for f in sorted(glob.glob(d + '/runs/*.npz')):
    z = np.load(f); its.append(z['mpc_iterations']); est.append(z['est_iterations'])
I = np.array(its); E = np.array(est)
print(I.shape, 'mean', I.mean(), 'sum max/step', I.max(0).sum(), 'sum mean/step', I.mean(0).sum(), 'ratio', I.max(0).sum()/I.mean(0).sum())
print('per-step max percentiles', np.percentile(I.max(0), [10, 50, 90, 99]))
print('est: mean', E.mean(), 'max/step mean', E.max(0).mean())
# how often is the max driven by a single lane
s = np.sort(I, 0)
print('mean(max - 2nd max)', (s[-1]-s[-2]).mean(), 'mean(max - 99th pct lane)', (s[-1]-s[-3]).mean())
h = np.bincount(I.ravel()); print('hist', list(enumerate(h)))
