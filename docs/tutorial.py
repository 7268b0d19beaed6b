# %% [markdown]
# # warp_softarm in ten minutes
#
# A script in notebook cells (`# %%`): read it top to bottom, run it whole
# (`python docs/tutorial.py [OUT]`, OUT defaults to a fresh temporary folder), or cell by cell in
# an editor that knows the markers (VS Code, Spyder, Jupytext). Every cell also checks what it
# shows, so the script is one of the tests (tests/test_tutorial.py runs it).
#
# The path: the arm's parameters -> the static optimal control that reaches a target -> a
# simulation driven by that control, which settles on the static shape -> a short dynamic
# optimal control with exact adjoint gradients -> a small study of several targets, stored as a
# Zarr dataset -> the dataset as a table -> a reachability map on its grid -> a figure.

# %%
import sys
import tempfile
from pathlib import Path

import numpy as np

import studies
import warp_softarm as ws
from warp_softarm.figures import new_figure, save_figure

OUT = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="softarm-tutorial-"))
OUT.mkdir(parents=True, exist_ok=True)
print(f"writing into {OUT}")

# %% [markdown]
# ## 1. The arm
#
# `make_params(N, ...)` samples the paper's profiles (bending stiffness eps, control stiffness mu,
# curvature gain omega, density rho, ...) on N + 1 joints of an arm of length 1, clamped at the
# origin and hanging along -y. `deactivate` is the set I of arclengths where the arm cannot be
# actuated (mu = 0); here the paper's Test 2, I = [0.35, 0.65]. The default discretization is the
# second-order "consistent" one (docs/model.md); `discretization="paper"` gives the paper's
# literal discrete arm.

# %%
N = 50
params = ws.make_params(N, deactivate=[[0.35, 0.65]])
print(f"N = {params.nodes}, discretization {params.discretization}, "
      f"{int(params.controlled.sum())} of {N + 1} joints actuated")
assert not params.controlled[(params.s > 0.36) & (params.s < 0.64)].any()  # no control inside I

# %% [markdown]
# ## 2. Static optimal reachability
#
# `solve_reach(params, targets)` minimizes J(u) = 1/2 int u^2 ds + |q(1) - q*|^2 / (2 tau) over
# the curvature controls |u| <= 1 for a whole batch of targets in one Warp launch (rows of
# `targets` are the batch; every result array has the batch as its leading axis). Several
# starts per target guard against local minima; `converged` says the KKT residual met `tol`.

# %%
targets = np.array([[0.3563, -0.4423],   # the paper's target q*
                    [0.2, -0.6]])
sol = ws.solve_reach(params, targets, tau=1e-4, n_starts=4)
for b in range(len(targets)):
    print(f"target {targets[b]}: J = {sol.cost[b]:.5f}, |q(1) - q*| = {sol.reach_error[b]:.2e}, "
          f"converged {bool(sol.converged[b])}")
assert sol.converged.all()
assert (sol.reach_error < 1e-2).all()  # both targets are reached (to the penalty's accuracy)

# %% [markdown]
# ## 3. Simulate the static optimum
#
# `simulate(params, u, T=, dt=)` integrates the arm's dynamics from rest (RATTLE: exact
# inextensibility; the internal step is chosen for stability, `dt` is only the output interval)
# for the batch of controls, here the two static optima held constant in time. With the paper's
# friction the arm settles, and the dynamics' equilibrium is the static solver's, so the tip
# ends where the static solution put it.

# %%
traj = ws.simulate(params, sol.u, T=10.0, dt=0.05, targets=targets)
settle = np.linalg.norm(traj.tip[-1] - sol.tip, axis=1)
print(f"{traj.substeps} internal steps per output interval; max link-length error "
      f"{traj.max_constraint_error:.1e}; |tip(T) - static tip| = {settle}")
assert traj.max_constraint_error < 1e-9
assert (settle < 1e-3).all()

# %% [markdown]
# ## 4. Dynamic optimal control
#
# The dynamic problem (paper Sec. 3.2) optimizes u(s, t) over a horizon T for the functional
# J(u) = 1/(2 tau) int |q(1, t) - q*|^2 dt + 1/2 int int u^2 ds dt + J_v(T) (kinetic energy at T).
# `DynamicObjective` evaluates J and its exact discrete adjoint gradient; `optimize_control`
# runs projected L-BFGS from a start (here the static optimum, constant in t). A small setting
# keeps this quick: N = 20, T = 0.2, controls every 0.01 s, five iterations.

# %%
small = ws.make_params(20, deactivate=[[0.35, 0.65]])
u_static = ws.solve_reach(small, targets[0]).u           # (1, N + 1)
objective = ws.DynamicObjective(small, targets[0], T=0.2, dt=1e-3, tau=1e-4, control_dt=0.01)
u0 = objective.constant_control(u_static)                 # (1, M, N + 1) on objective.control_times

# The gradient is the derivative of the J that `forward` computes: check one direction.
parts, grad = objective.gradient(u0)
rng = np.random.default_rng(0)
direction = rng.standard_normal(u0.shape) * objective.control_mask[:, None, :]
h = 1e-6  # the stiff curvature penalty bends J on scales of ~1e-5 in u: a larger step measures that, not the gradient
central = (objective.forward(u0 + h * direction).total_J - objective.forward(u0 - h * direction).total_J) / (2 * h)
adjoint = np.sum(grad * direction)
print(f"directional derivative: adjoint {adjoint:.8e}, central difference {central[0]:.8e}")
assert abs(adjoint - central[0]) <= 1e-5 * abs(adjoint)

result = ws.optimize_control(objective, u0, method="lbfgs", max_iterations=5)
print(f"J: {result.initial.total_J[0]:.4f} (static control) -> {result.parts.total_J[0]:.4f} "
      f"after {result.iterations[0]} iterations ({result.reason[0]})")
assert result.parts.total_J[0] < result.initial.total_J[0]  # accepted steps only decrease J

# %% [markdown]
# ## 5. A study: many targets, one stored dataset
#
# A `studies.Study` is data: a solver name, its factors (here one factor, the target) and the
# inputs every instance shares (`deactivation="paper-test2"` is the preset with the same set I,
# on the paper's arm; `nodes` sets N). `run_study` cuts it into shards (one batched solver call
# each), runs them (`workers=1`: in this process; the default uses every core, and
# `scheduler="tcp://..."` a Dask cluster) and writes every shard into one Zarr store,
# `OUT/study/study.zarr`. Rerunning into the same folder resumes: finished shards are kept.

# %%
line = np.column_stack([np.linspace(0.1, 0.9, 9), np.full(9, -0.45)])  # a row of targets, near to far
study = studies.Study("tutorial-line", "reach", studies.Factor("target", line.tolist()),
                      fixed={"nodes": N, "deactivation": "paper-test2"}, shard_size=4, seed=0)
study_dir = OUT / "study"
report, shards = studies.run_study(study, studies.StudyStore(study_dir, study), workers=1, progress=False)
print(f"{len(study)} instances in {len(shards)} shards")

# %% [markdown]
# ## 6. Read the study back
#
# `open_study(DIR)` returns an `xarray.Dataset`: one row per instance along `instance`, the
# factors as coordinates (`target_x`, `target_y`), the solver's outputs as variables (per-joint
# profiles such as `u` and `kappa` along `s`), provenance in `attrs`. Without the `s` profiles it
# is a tidy pandas table.

# %%
ds = studies.open_study(study_dir)
table = ds.drop_dims("s").to_dataframe()
print(table[["target_x", "target_y", "cost", "reach_error", "reached", "converged"]].to_string())
table.to_csv(OUT / "study_table.csv")

# The study is the same computation as calling the solver directly: one batch, same seed.
direct = ws.solve_reach(params, line, tau=1e-4, n_starts=4, seed=0)
np.testing.assert_allclose(table["cost"].to_numpy(), direct.cost, rtol=1e-10)
np.testing.assert_allclose(table["reach_error"].to_numpy(), direct.reach_error, rtol=1e-10, atol=1e-14)
np.testing.assert_allclose(ds["u"].to_numpy(), direct.u, rtol=1e-10, atol=1e-14)
assert ds.attrs["discretization"] == params.discretization

# %% [markdown]
# ## 7. A reachability map, on its grid
#
# `run_reachability_map` solves every target of a G x G grid inside the unit disc (here G = 16,
# a coarse N = 10 arm: a few seconds; `softarm study reachability-map` is the same from the
# shell). Its dataset opens on the map's natural axes, `(deactivation, y, x)`, with NaN at the
# cells outside the disc, so a map is one `.sel` away from a plot and means over `x` and `y` are
# fractions of the targets. `open_study(DIR, flat=True)` gives the flat, one-row-per-target form.

# %%
from studies.reachability import run_reachability_map

map_dir = OUT / "map"
map_result, _ = run_reachability_map(map_dir, grid=16, nodes=10, deactivation_sets="paper-test2", n_starts=2,
                                     workers=1, figures=False, recording=False, progress=False)
maps = studies.open_study(map_dir)
print(maps.cost.dims, dict(maps.sizes))
print("reached fraction per set:", maps.reached.mean(["x", "y"]).to_series().to_dict())
assert maps.cost.dims == ("deactivation", "y", "x")
assert int(np.isfinite(maps.cost).sum()) == map_result["n_instances"]  # NaN outside the disc

# %% [markdown]
# ## 8. A figure
#
# The figure helpers build matplotlib Figures without pyplot (nothing global, any backend):
# `new_figure` gives a Figure and its axes, `save_figure` writes it. Left: the static optimal
# shape for q* with the uncontrolled joints in grey, and where the simulation's tip ended.
# Middle: the study's reach error along the row of targets. Right: the map's optimal cost,
# plotted from the Dataset in one line (xarray labels the axes and the colour bar).

# %%
from matplotlib.colors import LogNorm

fig, (ax_arm, ax_map, ax_grid) = new_figure(1, 3, figsize=(15, 4.5), layout="constrained")
q = sol.q[0]
ax_arm.plot(q[:, 0], q[:, 1], "-", color="tab:blue", label="static optimum")
ax_arm.plot(q[~params.controlled, 0], q[~params.controlled, 1], ".", color="grey", label="uncontrolled joints")
ax_arm.plot(*targets[0], "x", color="tab:red", markersize=10, label="target q*")
ax_arm.plot(*traj.tip[-1, 0], "o", mfc="none", color="tab:green", label="simulated tip at T")
ax_arm.set_aspect("equal")
ax_arm.set(xlabel="x", ylabel="y", title="Test 2: static optimal shape")
ax_arm.legend(loc="upper right", fontsize=8)
ax_map.semilogy(table["target_x"], table["reach_error"], "o-")
ax_map.set(xlabel="target x (y = -0.45)", ylabel="reach error |q(1) - q*|", title="study: a row of targets")
maps.cost.sel(deactivation="paper-test2").plot(ax=ax_grid, norm=LogNorm())  # the map, on x and y
ax_grid.set(aspect="equal", title="Test 2: optimal cost over the targets")
figure_path = save_figure(fig, OUT / "tutorial.png")
print(f"figure: {figure_path}")
assert figure_path.stat().st_size > 0
