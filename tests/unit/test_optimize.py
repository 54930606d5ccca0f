"""Problem 1 solvers: improvement, constraints on a finer grid, gradients, decentralized vs
centralized, and the keep-the-previous-plan rule."""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from planner import gramian as gm
from planner import optimize as op
from planner.model import leader_frame_state, propagate_global
from planner.spline import InputSpline

TS = 0.05
R_INTENSITY = 0.3 * TS * TS
P0 = np.diag([0.4, 0.4, 0.4, 0.3])
TF = 15.0
CFG = op.PlannerConfig(max_wall_time_s=20.0)   # tests check results, not speed (shared CPU)


def scenario(seed, n=3):
    """Robots within 4.5 m of the leader, random initial-guess plans with |u| <= 1."""
    rng = np.random.default_rng(seed)
    q = np.zeros((n, 4))
    for k in range(1, n):
        r, a = rng.uniform(2.0, 4.0), rng.uniform(-np.pi, np.pi)
        q[k] = (r * np.cos(a), r * np.sin(a), rng.uniform(-0.5, 0.5), rng.uniform(-np.pi, np.pi))
    plans = {k: InputSpline(0.0, TF, rng.uniform(-1, 1, (4, CFG.n_ctrl))) for k in range(n)}
    return q, plans


def follower_problem(q, plans, i=1):
    inv = gm.inverse_noise_pairs(R_INTENSITY, q.shape[0])
    parent = op.spanning_tree(q[:, :3])
    priors = {j: gm.prior_info_z(P0, q[j, 3]) for j in range(1, q.shape[0])}
    nbrs = op.local_view(i, q, plans, inv, parent, priors)
    return nbrs, priors


def numpy_block_and_min_distance(q, own_plan, nbrs, i, fine=1):
    """Robot i's G~c block with the numpy Gramian path, and min distance on a grid
    ``fine`` times finer than the optimizer's (inputs: the continuous splines)."""
    k_steps = CFG.n_steps * fine
    h = TF / k_steps
    robots = [i] + [nb.vehicle_id for nb in nbrs]
    plans = [own_plan] + [nb.plan for nb in nbrs]
    u = np.stack([p.zoh_inputs(h, k_steps) for p in plans], axis=1)
    poses0 = np.stack([q[i]] + [nb.pose0 for nb in nbrs])
    poses, w = gm.sample_trajectory(poses0, u, h)
    diag, _ = gm.constructability_block_row(
        poses[:, 0], {k: poses[:, k] for k in range(1, len(robots))}, w,
        {k: nbrs[k - 1].inv_noise for k in range(1, len(robots))},
        prior_info_z_own=gm.prior_info_z(P0, q[i, 3]))
    dist = np.linalg.norm(poses[:, 1:, :3] - poses[:, :1, :3], axis=-1)
    return diag, dist.min(), u


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_local_same_improves_objective_and_shrinks_predicted_uncertainty(seed):
    q, plans = scenario(seed)
    nbrs, priors = follower_problem(q, plans)
    planner = op.LocalPlanner(CFG, op.Role.FOLLOWER, 2, op.Objective.SAME)
    res = planner.solve(0.0, TF, q[1], priors[1], nbrs, initial=plans[1], warm=False)
    assert res.status.converged, res.message
    assert res.objective > res.objective_initial
    # where IPOPT's time went (cg-planner bench's split): every function was timed, the
    # exact Hessian evaluated in every iteration, all inside the solve's wall time
    ev = res.eval_wall_s
    assert set(ev) == {"f", "grad_f", "g", "jac_g", "hess_l"} and min(ev.values()) >= 0
    assert ev["hess_l"] > 0 and sum(ev.values()) <= res.solve_time_s
    assert 0 <= res.regularized_iterations <= res.iterations
    before, _, _ = numpy_block_and_min_distance(q, plans[1], nbrs, 1)
    after, dmin, u = numpy_block_and_min_distance(q, res.plan, nbrs, 1, fine=10)
    # predicted P(tf) block: the inverse of robot 1's optimized block
    assert np.linalg.eigvalsh(np.linalg.inv(after))[-1] < np.linalg.eigvalsh(np.linalg.inv(before))[-1]
    # the CasADi objective is the numpy Gramian's metric (same discretization: fine=1)
    same_grid, _, _ = numpy_block_and_min_distance(q, res.plan, nbrs, 1)
    from planner.metrics import generalized_mean_min
    assert res.objective == pytest.approx(generalized_mean_min(same_grid, CFG.p), rel=1e-6)
    # bounds and collision hold on a grid ten times finer than the optimizer's
    assert np.all(np.abs(u) <= 1.0 + 1e-9)
    assert dmin >= CFG.collision_m


def test_gradients_of_every_objective_match_finite_differences():
    q, plans = scenario(4)
    nbrs, priors = follower_problem(q, plans)
    rng = np.random.default_rng(0)
    cases = []
    for role, objective, own_nbrs in [(op.Role.FOLLOWER, op.Objective.SAME, nbrs),
                                      (op.Role.FOLLOWER, op.Objective.TRACE, nbrs),
                                      (op.Role.LEADER, op.Objective.SAME,
                                       follower_problem(q, plans, i=0)[0])]:
        planner = op.LocalPlanner(CFG, role, 2, objective)
        pose = np.zeros(4) if role is op.Role.LEADER else q[1]
        values, _ = planner.parameters(0.0, TF, pose, priors[1], own_nbrs)
        cases.append((planner.built, planner.built.params.pack(values), 4 * CFG.n_ctrl))
    central = op.CentralPlanner(CFG, 3)
    inv = gm.inverse_noise_pairs(R_INTENSITY, 3)
    prior = gm.NumpyOps.block_diag([priors[1], priors[2]])
    values, _ = central.parameters(TF, q, prior, inv, [])
    cases.append((central.built, central.built.params.pack(values), 12 * CFG.n_ctrl))
    for built, p, n_c in cases:
        c = ca.SX.sym("c", n_c)
        grad = ca.Function("g", [c], [ca.gradient(built.objective_fn(c, p), c)])
        x = rng.uniform(-0.8, 0.8, n_c)
        g = np.asarray(grad(x)).ravel()
        f = lambda v: float(built.objective_fn(v, p))  # noqa: E731
        eps = 1e-6
        fd = np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(n_c)])
        # central differences: truncation O(eps^2 f''') and rounding O(1e-16 |f| / eps)
        assert np.allclose(g, fd, rtol=1e-4, atol=1e-6 * max(1.0, abs(f(x))))


def test_decentralized_same_reaches_fraction_of_centralized_lambda_min():
    """3 robots, same start: exact lambda_min of the whole G~c(-inf, tf) (numpy path).

    The centralized problem is the slow one (docs/performance.md): generous caps."""
    cfg = op.PlannerConfig(max_wall_time_s=600.0, max_iter=400)
    q, plans = scenario(7)
    n = 3
    inv = gm.inverse_noise_pairs(R_INTENSITY, n)
    parent = op.spanning_tree(q[:, :3])
    priors = {j: gm.prior_info_z(P0, q[j, 3]) for j in range(1, n)}
    prior_x = np.linalg.inv(np.kron(np.eye(n - 1), P0))

    def exact_lambda_min(plan_list):
        h = TF / 240
        u = np.stack([p.zoh_inputs(h, 240) for p in plan_list], axis=1)
        return np.linalg.eigvalsh(gm.constructability_gramian(q, u, h, noise_var=R_INTENSITY,
                                                              prior_info=prior_x))[0]

    planners = {i: op.LocalPlanner(cfg, op.Role.LEADER if i == 0 else op.Role.FOLLOWER, n - 1,
                                   op.Objective.SAME) for i in range(n)}

    def solve_one(i, current):
        nbrs = op.local_view(i, q, current, inv, parent, priors, clearance_sigmas=0.0)
        return planners[i].solve(0.0, TF, q[i], priors.get(i), nbrs, initial=current[i],
                                 warm=False)
    decentral, rounds = op.decentralized_round(solve_one, plans, range(n), jacobi=False,
                                               max_rounds=3)
    central = op.CentralPlanner(cfg, n)
    prior_z = gm.NumpyOps.block_diag([priors[1], priors[2]])
    res, central_plans = central.solve(0.0, TF, q, prior_z, inv, [(p, c) for c, p in parent.items()],
                                       initial=[plans[i] for i in range(n)], warm=False)
    assert res.status.converged
    lam_random = exact_lambda_min([plans[i] for i in range(n)])
    lam_dec = exact_lambda_min([decentral[i] for i in range(n)])
    lam_cen = exact_lambda_min(central_plans)
    assert lam_cen > lam_random and lam_dec > lam_random
    # measured on seed 7: decentralized SAME reaches 0.45 of the centralized optimum's
    # lambda_min (5574 / 12418).  Its followers start 1.1 m apart, inside the collision
    # requirement, so both solutions follow the separation rule
    # (PlannerConfig.collision_lower_bounds); before that rule they had to be 1.54 m apart
    # 0.3 s later and the ratio was 0.89 (11686 / 13062)
    print(f'lambda_min: random {lam_random:.1f} decentralized SAME {lam_dec:.1f} central {lam_cen:.1f}')
    assert lam_dec >= 0.40 * lam_cen


def test_central_hessian_auto_picks_exact_for_three_robots_limited_memory_above():
    assert op.CentralPlanner(op.PlannerConfig(), 3).hessian == "exact"
    assert op.CentralPlanner(op.PlannerConfig(), op.CENTRAL_EXACT_MAX_ROBOTS + 1).hessian \
        == "limited-memory"
    forced = op.PlannerConfig(central_hessian="exact")
    assert op.CentralPlanner(forced, 8).hessian == "exact"
    with pytest.raises(ValueError, match="central_hessian"):
        op.PlannerConfig(central_hessian="bfgs")


def test_limited_memory_central_reaches_most_of_the_exact_optimum_and_keeps_constraints():
    """The single-shooting, limited-memory centralized problem (what 8 robots fly) against
    the exact-Hessian one on the same 3-robot start, judged by the exact lambda_min of the
    whole G~c(-inf, tf) (numpy Gramian), and its distances on a grid 10x finer."""
    q, plans = scenario(11)
    n = 3
    inv = gm.inverse_noise_pairs(R_INTENSITY, n)
    parent = op.spanning_tree(q[:, :3])
    edges = [(p, c) for c, p in parent.items()]
    priors = [gm.prior_info_z(P0, q[j, 3]) for j in range(1, n)]
    prior_z = gm.NumpyOps.block_diag(priors)
    prior_x = np.linalg.inv(np.kron(np.eye(n - 1), P0))
    fine = 10 * CFG.n_steps
    h = TF / fine

    def exact_lambda_min_and_distance(plan_list):
        u = np.stack([p.zoh_inputs(h, fine) for p in plan_list], axis=1)
        lam = np.linalg.eigvalsh(gm.constructability_gramian(q, u, h, noise_var=R_INTENSITY,
                                                             prior_info=prior_x))[0]
        poses, _ = gm.sample_trajectory(q, u, h)
        d = min(np.linalg.norm(poses[:, a, :3] - poses[:, b, :3], axis=-1).min()
                for a in range(n) for b in range(a + 1, n))
        edge = max(np.linalg.norm(poses[1:, a, :3] - poses[1:, b, :3], axis=-1).max()
                   for a, b in edges)
        return lam, d, edge

    solved = {}
    for mode in ("exact", "limited-memory"):
        cfg = op.PlannerConfig(max_wall_time_s=600.0, max_iter=400, central_hessian=mode)
        planner = op.CentralPlanner(cfg, n)
        assert planner.hessian == mode
        res, out = planner.solve(0.0, TF, q, prior_z, inv, edges,
                                 initial=[plans[i] for i in range(n)], warm=False)
        assert res.status.accepted and not res.kept_previous, (mode, res.message)
        solved[mode] = exact_lambda_min_and_distance(out)
    lam_random = exact_lambda_min_and_distance([plans[i] for i in range(n)])[0]
    lam_exact, lam_lbfgs = solved["exact"][0], solved["limited-memory"][0]
    print(f"lambda_min: random {lam_random:.1f} exact {lam_exact:.1f} "
          f"limited-memory {lam_lbfgs:.1f}")
    assert lam_lbfgs > lam_random
    # measured: limited-memory / exact = 1.005 on seed 11 (1.00-1.05 on seeds 3, 5, 7, 13:
    # 400 L-BFGS iterations end at a local optimum at least as good as the exact solve's)
    assert lam_lbfgs >= 0.95 * lam_exact
    for mode, (_, d_min, edge_max) in solved.items():
        # the rows hold at the optimizer's samples; between them a pair can close at most
        # by the closing speed over a quarter step, which is what the requirement adds
        assert d_min >= CFG.collision_m, (mode, d_min)
        # tree edges: within keep_within at the samples; between them the same argument
        assert edge_max <= CFG.keep_within_m + CFG.max_closing_speed_m_s * TF / CFG.n_steps / 4, \
            (mode, edge_max)


def test_timeout_keeps_previous_plan_and_says_so():
    q, plans = scenario(3)
    nbrs, priors = follower_problem(q, plans)
    planner = op.LocalPlanner(CFG, op.Role.FOLLOWER, 2)
    first = planner.solve(0.0, TF, q[1], priors[1], nbrs, initial=plans[1], warm=False)
    assert first.status.converged
    hurried = op.LocalPlanner(op.PlannerConfig(max_wall_time_s=1e-4), op.Role.FOLLOWER, 2)
    hurried.current = first.plan
    res = hurried.solve(1.0, TF - 1.0, q[1], priors[1], nbrs)
    assert res.status is op.SolveStatus.TIMEOUT
    assert res.kept_previous and res.plan is first.plan and hurried.current is first.plan


def _keeps_constraints(q, plan, nbrs, i=1) -> bool:
    """numpy check of a plan against the optimizer's rows on its own grid: collision with
    the sampling margin (and no clearance: these scenarios have none), tree edges within
    keep_within (the scenarios start within it, so the shrink rule does not apply)."""
    h = TF / CFG.n_steps
    own = op.predict_poses(q[i], plan, 0.0, TF, CFG.n_steps)[1:, :3]
    for nb in nbrs:
        d = np.linalg.norm(own - op.predict_poses(nb.pose0, nb.plan, 0.0, TF, CFG.n_steps)[1:, :3],
                           axis=1)
        if np.any(d < CFG.collision_m + CFG.max_closing_speed_m_s * h / 4.0 - 1e-4):
            return False
        if nb.tree_edge and np.any(d > CFG.keep_within_m + 1e-4):
            return False
    return True


def test_interrupted_solve_flies_its_iterate_only_when_feasible_and_better():
    """A solve stopped by the iteration limit (deterministic, unlike the wall-time cap,
    which takes the same path) takes its last iterate as the plan only if that iterate keeps
    every constraint and either improves the initial guess by MIN_IMPROVEMENT or the guess
    broke a constraint; otherwise the previous plan stays.  Checked with numpy (predicted
    poses, the numpy Gramian) and on a grid ten times finer than the optimizer's."""
    from planner.metrics import generalized_mean_min

    def interrupted(q, nbrs, priors, guess, k, objective=op.Objective.SAME):
        planner = op.LocalPlanner(replace(CFG, max_iter=k), op.Role.FOLLOWER, 2, objective)
        planner.current = guess
        return planner, planner.solve(0.0, TF, q[1], priors[1], nbrs, initial=guess, warm=False)

    def flown_safely(q, plan, nbrs):
        _, dmin, _ = numpy_block_and_min_distance(q, plan, nbrs, 1, fine=10)
        return dmin >= CFG.collision_m and _keeps_constraints(q, plan, nbrs)

    # 1. random guesses, which break tree-edge rows: any feasible iterate is taken
    outcomes = set()
    for seed in (0, 2, 3):
        q, plans = scenario(seed)
        nbrs, priors = follower_problem(q, plans)
        assert not _keeps_constraints(q, plans[1], nbrs)
        for k in (1, 3, 8):
            planner, res = interrupted(q, nbrs, priors, plans[1], k)
            outcomes.add(res.status)
            if res.status is op.SolveStatus.FEASIBLE:
                assert not res.kept_previous and planner.current is res.plan
                assert flown_safely(q, res.plan, nbrs)
                assert res.max_violation_m <= op.FEASIBILITY_TOL_M
            else:
                assert res.status is op.SolveStatus.ITERATION_LIMIT
                # the previous plan stays, unless it would hit a neighbour: then braking
                assert (res.kept_previous and res.plan is plans[1]) or (
                    "braking" in res.message and np.all(res.plan.control_points == 0.0))
    assert outcomes == {op.SolveStatus.FEASIBLE, op.SolveStatus.ITERATION_LIMIT}

    q, plans = scenario(0)
    nbrs, priors = follower_problem(q, plans)
    optimum = op.LocalPlanner(CFG, op.Role.FOLLOWER, 2).solve(
        0.0, TF, q[1], priors[1], nbrs, initial=plans[1], warm=False)
    assert optimum.status.converged
    # 2. the converged optimum as the plan in force: a few more iterations cannot improve it
    # by 0.1 %, so it stays, although those iterates are feasible
    for k in (1, 2, 4):
        _, res = interrupted(q, nbrs, priors, optimum.plan, k)
        assert res.status is op.SolveStatus.ITERATION_LIMIT, (k, res.status)
        assert res.kept_previous and res.plan is optimum.plan
    # 3. a feasible but suboptimal plan in force (the trace objective's optimum, same
    # constraints): the interrupted SAME solve improves it and is taken
    trace = op.LocalPlanner(CFG, op.Role.FOLLOWER, 2, op.Objective.TRACE).solve(
        0.0, TF, q[1], priors[1], nbrs, initial=plans[1], warm=False)
    assert trace.status.converged and _keeps_constraints(q, trace.plan, nbrs)
    before, _, _ = numpy_block_and_min_distance(q, trace.plan, nbrs, 1)
    for k in (1, 2, 4):
        _, res = interrupted(q, nbrs, priors, trace.plan, k)
        assert res.status is op.SolveStatus.FEASIBLE, (k, res.status)
        assert flown_safely(q, res.plan, nbrs)
        after, _, _ = numpy_block_and_min_distance(q, res.plan, nbrs, 1)
        gain = generalized_mean_min(after, CFG.p) / generalized_mean_min(before, CFG.p)
        assert gain >= 1.0 + op.MIN_IMPROVEMENT, (k, gain)


def test_bad_parameters_raise_value_error():
    q, plans = scenario(0)
    nbrs, priors = follower_problem(q, plans)
    planner = op.LocalPlanner(CFG, op.Role.FOLLOWER, 2)
    with pytest.raises(ValueError, match="own_pose0"):
        planner.solve(0.0, TF, np.array([np.nan, 0, 0, 0]), priors[1], nbrs)
    with pytest.raises(ValueError, match="horizon_s"):
        planner.solve(0.0, -1.0, q[1], priors[1], nbrs)
    with pytest.raises(ValueError, match="neighbours"):
        planner.solve(0.0, TF, q[1], priors[1], nbrs * 2)
    with pytest.raises(ValueError, match="collision_m"):
        op.PlannerConfig(collision_m=6.0)
    with pytest.raises(ValueError, match="warm_acceptable_tol"):
        op.PlannerConfig(tol=1e-3, warm_acceptable_tol=1e-4)    # looser than the full stop
    with pytest.raises(ValueError, match="warm_acceptable_iter"):
        op.PlannerConfig(warm_acceptable_iter=0)


def test_long_tree_edge_must_shrink_and_is_not_relaxed():
    q, plans = scenario(3)
    nbrs, priors = follower_problem(q, plans)
    planner = op.LocalPlanner(CFG, op.Role.FOLLOWER, 2)
    # a tree-edge neighbour (hovering) 6.5 m away, beyond keep_within (5 m): the edge must
    # shrink at edge_shrink_speed_m_s until within, which is feasible, so no relaxation
    far = q[1].copy()
    far[0] += 6.5
    res = planner.solve(0.0, TF, q[1], priors[1],
                        [op.NeighbourInfo(0, far, None, nbrs[0].inv_noise, tree_edge=True)])
    assert res.status.converged and "relaxed" not in res.message
    own = op.predict_poses(q[1], res.plan, 0.0, TF, CFG.n_steps)[1:, :3]
    t_s = 0.5 * TF / CFG.n_steps * np.arange(1, CFG.n_samples)
    allowed = np.maximum(CFG.keep_within_m, 6.5 - CFG.edge_shrink_speed_m_s * t_s)
    assert np.all(np.linalg.norm(own - far[:3], axis=1) <= allowed + 1e-3)


def test_infeasible_connectivity_is_relaxed_but_collision_never_is():
    q, plans = scenario(3)
    nbrs, priors = follower_problem(q, plans)
    # shrinking a 6.5 m edge at 5 m/s is beyond the input box: infeasible with the edge,
    # so the tree edge is dropped and the solve retried
    planner = op.LocalPlanner(replace(CFG, edge_shrink_speed_m_s=5.0), op.Role.FOLLOWER, 2)
    far = q[1].copy()
    far[0] += 6.5
    res = planner.solve(0.0, TF, q[1], priors[1],
                        [op.NeighbourInfo(0, far, None, nbrs[0].inv_noise, tree_edge=True)])
    assert res.status.converged and "connectivity relaxed" in res.message
    strict = op.LocalPlanner(op.PlannerConfig(max_wall_time_s=20.0, relax_connectivity=False,
                                              edge_shrink_speed_m_s=5.0),
                             op.Role.FOLLOWER, 2)
    res = strict.solve(0.0, TF, q[1], priors[1],
                       [op.NeighbourInfo(0, far, None, nbrs[0].inv_noise, tree_edge=True)])
    assert not res.status.accepted


def test_unsafe_previous_plan_is_replaced_by_braking():
    q, plans = scenario(3)
    nbrs, priors = follower_problem(q, plans)
    # separating at 5 m/s is beyond the input box: a pair found inside yl cannot comply,
    # so the problem is infeasible
    planner = op.LocalPlanner(replace(CFG, separation_speed_m_s=5.0), op.Role.FOLLOWER, 2)
    # the plan in force flies straight at a hovering neighbour 3 m ahead (body x = world x
    # for yaw 0); the neighbour is placed inside yl now
    pose = np.array([0.0, 0.0, 0.0, 0.0])
    ahead = InputSpline(0.0, TF, np.vstack([np.full(CFG.n_ctrl, 1.0), np.zeros((3, CFG.n_ctrl))]))
    planner.current = ahead
    blocker = [op.NeighbourInfo(2, np.array([0.3, 0.0, 0.0, 0.0]), None, nbrs[0].inv_noise)]
    res = planner.solve(0.0, TF, pose, priors[1], blocker)
    assert not res.status.accepted
    assert not res.kept_previous and "braking" in res.message
    assert np.all(res.plan.control_points == 0.0)


def test_pair_found_inside_the_collision_distance_must_separate_and_can():
    """A neighbour 1.2 m away (inside yl + L h / 4 = 1.54 m): the problem stays feasible and
    the plan's samples keep d >= min(required, d0 + v_sep t) (the separation rule)."""
    q, plans = scenario(4)
    nbrs, priors = follower_problem(q, plans)
    pose = np.array([0.0, 0.0, 0.0, 0.0])
    close = [op.NeighbourInfo(0, np.array([1.2, 0.0, 0.0, 0.0]), None, nbrs[0].inv_noise)]
    planner = op.LocalPlanner(CFG, op.Role.FOLLOWER, 1)
    res = planner.solve(0.0, TF, pose, priors[1], close)
    assert res.status.converged
    own = op.predict_poses(pose, res.plan, 0.0, TF, CFG.n_steps)[1:, :3]
    d = np.linalg.norm(own - np.array([1.2, 0.0, 0.0]), axis=1)
    h = TF / CFG.n_steps
    required = CFG.collision_m + CFG.max_closing_speed_m_s * h / 4.0
    t = 0.5 * h * np.arange(1, CFG.n_samples)
    floor = np.minimum(required, 1.2 + CFG.separation_speed_m_s * t)
    # IPOPT's constraint tolerance (1e-4 scaled) on distances of order 1 m
    assert np.all(d >= floor - 1e-3)
    assert d[-1] >= required - 1e-3
    lb = CFG.collision_lower_bounds(1.2, 0.0, TF)
    assert lb[0] < 0.0 and lb[-1] == 0.0
    assert np.all(CFG.collision_lower_bounds(3.0, 0.0, TF) == 0.0)


def test_conflicting_long_edges_are_relaxed_to_not_growing_before_being_dropped():
    """Two hovering tree neighbours 6.5 m away, 160 degrees apart (Table III's conflicting
    edges): they are 12.8 m apart, so both edges cannot shrink to keep_within (2 x 5 m <
    12.8 m) and the problem is infeasible; the first relaxation lifts only the shrink
    requirement (a lens about 0.2 m thick and 1.1 m wide where neither edge is longer than
    6.5 m), and the plan keeps both edges within their present 6.5 m on the solver's grid.
    Dropping the edges, as before, let the robot fly wherever the information was."""
    q, plans = scenario(3)
    nbrs, priors = follower_problem(q, plans)
    planner = op.LocalPlanner(CFG, op.Role.FOLLOWER, 2)
    pose = np.array([0.0, 0.0, 0.0, 0.0])
    a = np.deg2rad(160.0)
    sides = [op.NeighbourInfo(0, np.array([6.5, 0.0, 0.0, 0.0]), None, nbrs[0].inv_noise, True),
             op.NeighbourInfo(2, np.array([6.5 * np.cos(a), 6.5 * np.sin(a), 0.0, 0.0]), None,
                              nbrs[0].inv_noise, True)]
    res = planner.solve(0.0, TF, pose, priors[1], sides, initial=plans[1], warm=False)
    assert res.status is op.SolveStatus.OPTIMAL, res.message
    assert "connectivity relaxed (tree edges may not grow)" in res.message
    own = op.predict_poses(pose, res.plan, 0.0, TF, CFG.n_steps)[1:, :3]
    for nb in sides:
        d = np.linalg.norm(own - nb.pose0[:3], axis=1)
        # IPOPT's constraint tolerance at OPTIMAL (1e-4, on rows in metres), with margin
        assert d.max() <= 6.5 + 1e-3, (nb.vehicle_id, d.max())


def test_edges_that_cannot_all_be_kept_become_elastic_not_dropped():
    """Two tree neighbours 4 m away on either side, flying apart at 1 m/s: no motion keeps
    both edges from growing beyond keep_within (5 m), so even the first relaxation is
    infeasible.  The edges then become elastic (their growth penalized, not forbidden): the
    robot stays between them, each edge growing only as fast as the pair separates.
    (Dropping them let a leader with six tree edges fly off from five robots, Table III.)
    Bound: off the midpoint by delta, the penalty (weight W = 10 per m^2, on the mean square
    over the samples, 3/4 of which are stretched, on both edges) grows by 2 x 3/4 W delta^2
    = 15 delta^2, while the metric term is scaled to ~1 at the initial guess; a gain of
    at most ~2 gives delta < 0.4 m: both edges within 4 + t + 0.5 m at every sample."""
    q, plans = scenario(3)
    nbrs, priors = follower_problem(q, plans)
    horizon = 4.0
    pose = np.array([0.0, 0.0, 0.0, 0.0])
    away = [InputSpline(0.0, horizon, np.vstack([np.full(CFG.n_ctrl, sign), np.zeros((3, CFG.n_ctrl))]))
            for sign in (1.0, -1.0)]
    sides = [op.NeighbourInfo(0, np.array([4.0, 0.0, 0.0, 0.0]), away[0], nbrs[0].inv_noise, True),
             op.NeighbourInfo(2, np.array([-4.0, 0.0, 0.0, 0.0]), away[1], nbrs[0].inv_noise, True)]
    planner = op.LocalPlanner(CFG, op.Role.FOLLOWER, 2)
    res = planner.solve(0.0, horizon, pose, priors[1], sides, warm=False)
    assert res.status.converged, res.message
    assert "connectivity relaxed (tree edges elastic)" in res.message
    own = op.predict_poses(pose, res.plan, 0.0, horizon, CFG.n_steps)[1:, :3]
    t_s = 0.5 * horizon / CFG.n_steps * np.arange(1, CFG.n_samples)
    for nb in sides:
        theirs = op.predict_poses(nb.pose0, nb.plan, 0.0, horizon, CFG.n_steps)[1:, :3]
        d = np.linalg.norm(own - theirs, axis=1)
        assert np.all(d <= 4.0 + t_s + 0.5), (nb.vehicle_id, np.max(d - 4.0 - t_s))
    # with one of them the problem is feasible: no relaxation
    alone = op.LocalPlanner(CFG, op.Role.FOLLOWER, 2).solve(0.0, horizon, pose, priors[1],
                                                            sides[:1], warm=False)
    assert "relaxed" not in alone.message


def test_kept_plan_that_stretches_a_tree_edge_is_replaced_by_braking():
    """A failed solve keeps the plan in force only if that plan keeps each tree edge within
    max(keep_within, its length now): a plan flying away from its tree parent (the Table III
    robot lost after a solve hit the wall cap) is replaced by zero inputs."""
    q, plans = scenario(3)
    nbrs, priors = follower_problem(q, plans)
    pose = np.array([0.0, 0.0, 0.0, 0.0])
    parent = [op.NeighbourInfo(0, np.array([4.0, 0.0, 0.0, 0.0]), None, nbrs[0].inv_noise, True)]
    away = InputSpline(0.0, TF, np.vstack([np.full(CFG.n_ctrl, -0.5), np.zeros((3, CFG.n_ctrl))]))
    towards = InputSpline(0.0, TF, np.vstack([np.full(CFG.n_ctrl, 0.05), np.zeros((3, CFG.n_ctrl))]))
    for plan, brakes in ((away, True), (towards, False)):
        hurried = op.LocalPlanner(replace(CFG, max_wall_time_s=1e-4), op.Role.FOLLOWER, 2)
        hurried.current = plan
        res = hurried.solve(0.0, TF, pose, priors[1], parent)
        assert res.status is op.SolveStatus.TIMEOUT
        if brakes:      # 4 m growing to 11.5 m: beyond max(5, 4) m
            assert not res.kept_previous and "stretches a tree edge: braking" in res.message
            assert np.all(res.plan.control_points == 0.0) and hurried.current is res.plan
        else:           # 4 m shrinking to 3.25 m (yl + clearance is 1 m): flown on
            assert res.kept_previous and res.plan is plan


def test_a_plan_holding_its_tree_edge_at_keep_within_is_flown_on_after_a_timeout():
    """No false alarm: the optimum of a robot whose tree parent hovers 4.8 m away holds the
    edge at keep_within (5 m, the information pulls it out); a re-solve 1 s later that times
    out samples the kept plan on a shifted grid, between the old samples, where the edge is
    up to ~(v h/4)^2 / (2 keep_within) longer: within the check's slack, so it flies on."""
    q, plans = scenario(3)
    nbrs, priors = follower_problem(q, plans)
    pose = np.array([0.0, 0.0, 0.0, 0.0])
    parent = [op.NeighbourInfo(0, np.array([4.8, 0.0, 0.0, 0.0]), None, nbrs[0].inv_noise, True)]
    first = op.LocalPlanner(CFG, op.Role.FOLLOWER, 1).solve(0.0, TF, pose, priors[1], parent,
                                                            initial=plans[1], warm=False)
    assert first.status.converged
    own = op.predict_poses(pose, first.plan, 0.0, TF, CFG.n_steps)[1:, :3]
    assert np.linalg.norm(own - parent[0].pose0[:3], axis=1).max() >= CFG.keep_within_m - 1e-2
    later = op.predict_poses(pose, first.plan, 0.0, 1.0, 1)[-1]       # the pose 1 s on
    hurried = op.LocalPlanner(replace(CFG, max_wall_time_s=1e-4), op.Role.FOLLOWER, 1)
    hurried.current = first.plan
    res = hurried.solve(1.0, TF - 1.0, later, priors[1], parent)
    assert res.status is op.SolveStatus.TIMEOUT
    assert res.kept_previous and res.plan is first.plan, res.message


def _jacobi_pair(seed, rule, window_s=3.0):
    """Followers 1 and 2 of ``scenario(seed)`` re-plan at the same time, each against the
    other's old plan (a Jacobi update: what the daemons do); returns the new plans' distance
    on a grid ten times finer than the optimizer's within the window, the times, the
    distance now and the pair's clearance."""
    cfg = replace(CFG, collision_rule=rule, halfspace_window_s=window_s)
    q, plans = scenario(seed)
    inv = gm.inverse_noise_pairs(R_INTENSITY, 3)
    parent = op.spanning_tree(q[:, :3])
    priors = {j: gm.prior_info_z(P0, q[j, 3]) for j in range(1, 3)}
    new, clear = {}, 0.0
    for i in (1, 2):
        nbrs = op.local_view(i, q, plans, inv, parent, priors)
        planner = op.LocalPlanner(cfg, op.Role.FOLLOWER, 2, op.Objective.SAME)
        res = planner.solve(0.0, TF, q[i], priors[i], nbrs, initial=plans[i], warm=False,
                            own_plan=plans[i])
        assert res.status.accepted, (seed, rule, res.message)
        new[i] = res.plan
        clear = next(nb.clearance_m for nb in nbrs if nb.vehicle_id == 3 - i)
    k_fine = CFG.n_steps * 10
    t = np.linspace(0.0, TF, 2 * k_fine + 1)
    a = op.predict_poses(q[1], new[1], 0.0, TF, k_fine)[:, :3]
    b = op.predict_poses(q[2], new[2], 0.0, TF, k_fine)[:, :3]
    inside = t <= window_s
    d0 = float(np.linalg.norm(q[1, :3] - q[2, :3]))
    return np.linalg.norm(a - b, axis=1)[inside], t[inside], d0, clear


def test_halfspace_rule_keeps_pairs_apart_when_both_replan_at_once():
    """The distance rule keeps yl from the neighbour's old plan, which the neighbour is
    leaving at that very moment: in seed 2 the two new plans come within 0.54 m.  The
    half-space rule keeps each robot on its side of the plane between the two old plans at
    half the requirement, so the new pair keeps the whole of it on a 10x finer grid: yl +
    clearance, or, for a pair found closer, its distance now growing at v_sep (the
    sampling margin L h/4 covers the instants between samples)."""
    d, _, _, clear = _jacobi_pair(2, "distance")
    assert d.min() < CFG.collision_m
    h = TF / CFG.n_steps
    for seed in range(8):
        d, t, d0, clear = _jacobi_pair(seed, "halfspace")
        bound = np.minimum(CFG.collision_m + clear,
                           d0 + CFG.separation_speed_m_s * t - CFG.max_closing_speed_m_s * h / 4)
        assert np.all(d >= bound - 1e-3), (seed, float(np.min(d - bound)))


def test_prepare_builds_both_ipopt_instances_before_the_first_solve():
    # a shape no other test builds (the problems are cached per configuration and shape)
    planner = op.LocalPlanner(replace(CFG, n_steps=7), op.Role.FOLLOWER, 3)
    assert planner.built.solvers == {}
    planner.prepare()
    assert set(planner.built.solvers) == {False, True}


def test_warm_resolve_stops_at_the_acceptable_level_and_keeps_its_rows():
    """A receding-horizon re-solve (1 s later, warm-started from the plan in force and its
    multipliers) stops at IPOPT's acceptable level (PlannerConfig.warm_acceptable_tol), in
    fewer iterations than the same re-solve run to the full tolerance; its plan keeps yl on
    a grid ten times finer than the optimizer's (the sampling margin covers what lies
    between samples) up to ACCEPTABLE_VIOLATION_M, never does worse than the plan in force,
    and keeps at least 0.9 of the full re-solve's metric (the bench's worst over 30 such
    re-solves was 0.94, its median 0.999: docs/performance.md, session 13)."""
    from planner import bench

    sc = bench.local_scenario(np.random.default_rng(0), 2, wall_cap_s=CFG.max_wall_time_s)
    first = op.LocalPlanner(sc.cfg, op.Role.FOLLOWER, 2)
    assert first.solve(*sc.solve_args(), warm=False).status.converged
    later = sc.advanced(first.current)                     # everyone flew 1 s of their plan
    full = replace(sc.cfg, warm_acceptable_tol=10 * sc.cfg.tol, warm_acceptable_iter=5)
    results = {}
    for name, cfg in (("acceptable", sc.cfg), ("full", full)):
        planner = op.LocalPlanner(cfg, op.Role.FOLLOWER, 2)
        planner.current, planner._lam = first.current, first._lam
        results[name] = planner.solve(*later.solve_args(), warm=True)
    acc, ref = results["acceptable"], results["full"]
    assert acc.status.converged and ref.status is op.SolveStatus.OPTIMAL
    assert acc.iterations < ref.iterations, (acc.iterations, ref.iterations)
    assert acc.objective >= acc.objective_initial
    assert acc.objective >= 0.9 * ref.objective, acc.objective / ref.objective
    assert acc.max_violation_m <= op.ACCEPTABLE_VIOLATION_M
    t0, horizon, pose0, _, nbrs = later.solve_args()
    fine = 10 * sc.cfg.n_steps
    own = op.predict_poses(pose0, acc.plan, t0, horizon, fine)[1:, :3]
    for nb in nbrs:
        other = op.predict_poses(nb.pose0, nb.plan, t0, horizon, fine)[1:, :3]
        dmin = np.linalg.norm(own - other, axis=1).min()
        assert dmin >= sc.cfg.collision_m - op.ACCEPTABLE_VIOLATION_M, (nb.vehicle_id, dmin)
