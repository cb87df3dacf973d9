"""The pure-JAX core: the maths of GPS, each module on its own and tested against an
independent reference. No MuJoCo, no file I/O, nothing of the iteration or the run shell
(checked by import-linter, pyproject.toml).

types (controllers, dynamics, cost, samples), linalg (Cholesky, Gaussian factors), lqr
(the backward pass), trajopt (the KL-constrained C-step), dynamics (the linear-Gaussian
fit), gmm and prior (the mixture priors), policy (the network and its linearisation), cost
(quadratic expansion), rollout (batched sampling), env (the system interface).
"""
