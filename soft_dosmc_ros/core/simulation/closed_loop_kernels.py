"""The offline closed loop (``closed_loop.run_closed_loop``) in one kernel call.

:func:`run_ticks` runs ticks ``0 .. n_ticks - 1`` exactly as the Python loop of
:func:`~.closed_loop.run_closed_loop` does, calling the same stage kernels in the same order
with the same arguments, and drawing the same random numbers from the same
``numpy.random.Generator`` in the same order (numba's ``rng.normal`` / ``rng.random`` are
NumPy's algorithms on the shared bit generator):

1. mocap capture of the true arm (``model.kernels.frames``, the base and marker transforms by
   ``np.dot`` like numpy's ``@``), position noise ``(S, 3)``, rotation noise ``(S, 3)``,
   one uniform per body for the drops (each only when enabled), ``mocap_kernels.perturb_poses``;
2. the estimator: an incomplete frame (a dropped body, a non-finite pose, a stamp that does
   not advance) skips the tick; else ``ik.mocap_inverse_kinematics`` and the velocity
   estimator's update kernel (``kalman_update`` or ``savgol_update``);
3. the control stack: ``model.kernels.terms`` of the controlled arm, ``observer_step`` with
   the applied ``u``, the law's box kernel (``dosmc_step_box``, ``gc_pid_step_box``,
   ``ismc_step_box``);
4. the pressure mapper (``chambers.structured_inputs`` of the controlled sub-map, the idle
   inputs elsewhere, everything vented for a non-finite ``tau``); the command is queued for
   ``t + latency``;
5. the ground-truth disturbance ``d_true`` on the controlled coordinates
   (``plant_kernels.true_accelerations``, ``terms`` of the nominal model, ``lu_solve_vector``);
6. the plant advances to ``t_{k+1}`` (``plant_kernels.advance``), split where queued commands
   arrive; the regulator noise of each advance is drawn as ``(substeps, m)`` before the call.

Every stage's state lives in arrays owned by the caller (updated in place), every recorded
series in preallocated output arrays. Nothing here raises: the first failure stops the loop
and is returned as ``(status, tick)`` (``STATUS_*``); the caller then knows that tick's stage
raised in the Python loop (it reruns that loop to raise the same error).

Cost (``paper_sim_2seg.yaml``, 25 s, DOSMC: 12 500 ticks, 25 000 plant substeps; shared
2-core host at load 1.5-4): 0.9-1.1 s per call, against 4.4-5.5 s for the Python loop.
Nearly all of it is model evaluations, five per tick at 11-15 us each here: two plant
substeps, the controlled arm's ``terms``, and the ground truth ``d_true`` (the true
accelerations and the nominal ``terms`` at the plant state); IK 4-6 us, the mocap frame 2 us,
observer + law + mapper + noise + the rest about 7 us. The reference table built before the
call (one ``reference.at`` per tick, in Python) adds 0.1-0.2 s.
"""
from __future__ import annotations

import math

import numpy as np

from ..actuation.chambers import structured_inputs
from ..control.kernels import (OUT_STATE, OUT_TAU, OUT_U, OUT_U_C, SATURATED, STATE_UPDATED,
                               dosmc_step_box, gc_pid_step_box, ismc_step_box)
from ..estimation.velocity_kernels import kalman_update, savgol_update
from ..jit import kernel
from ..linalg import lu_solve_vector
from ..model.ik import mocap_inverse_kinematics
from ..model.kernels import frames, model_work, terms_in
from ..observer import observer_step
from . import plant_kernels as _pk
from .mocap_kernels import perturb_poses

#: law codes of :func:`run_ticks`
LAW_DOSMC = 0
LAW_GC_PID = 1
LAW_ISMC = 2

#: velocity estimator codes
VEL_KALMAN = 0
VEL_SAVGOL = 1

#: statuses of :func:`run_ticks` (with the tick at which the loop stopped)
STATUS_OK = 0
STATUS_VELOCITY = 1      #: the velocity estimator refused the first estimate / a singular fit
STATUS_TERMS = 2         #: the controlled model's inertia is not positive definite
STATUS_OBSERVER = 3      #: the observer's estimate is not finite (or a bad state shape)
STATUS_LAW = 4           #: the law kernel returned a negative status
STATUS_GROUND_TRUTH = 5  #: the true or nominal model failed at the plant state (d_true)
STATUS_PLANT = 6         #: the plant left the model's range or hit a singular inertia
STATUS_DT = 7            #: a non-positive control interval


@kernel(allocates=False)
def count_substeps(t, until, internal_dt):
    """Substeps :func:`.plant_kernels.advance` takes from ``t`` to ``until`` (its loop's
    arithmetic, as :meth:`SimulatedPlant.substep_times` counts them)."""
    count = 0
    remaining = until - t
    while remaining > 1e-12:
        h = min(internal_dt, remaining)
        count += 1
        t += h
        remaining = until - t
    return count


@kernel
def plant_advance(plant, q, qd, p, reg_pending, t0, until, command, rng, p_meas, info):
    """:meth:`SimulatedPlant.advance` on the plant state held in place (``q``, ``qd``, the
    delivered ``p``, the regulator's delay line); ``p_meas`` the measured inputs at
    ``until``. Returns a ``plant_kernels`` status."""
    (model, A, internal_dt, rk4, bounds, lag, rate, noise_std, dist_kind, dist_params,
     table, dl_index, rest_length, _) = plant
    m = p.shape[0]
    if not until - t0 > 1e-12:                 # nothing to integrate
        for j in range(m):
            p_meas[j] = p[j]
        if not _pk.in_range(q, qd, dl_index, rest_length):
            return _pk.OUT_OF_RANGE
        return _pk.OK
    rows = 0
    if noise_std > 0.0:
        rows = count_substeps(t0, until, internal_dt)
    noise = np.empty((rows, m))
    for s in range(rows):
        for j in range(m):
            noise[s, j] = rng.normal(0.0, noise_std)
    return _pk.advance(model, A, t0, until, internal_dt, rk4, q, qd, p, reg_pending, command,
                       bounds, lag, rate, noise, dist_kind, dist_params, table, dl_index,
                       rest_length, p_meas, info)


@kernel
def run_ticks(n_ticks, dt, latency, rng, mocap, estimator, stack, mapper, plant, state,
              reference, rec, record_frames, ground_truth):
    """Ticks ``0 .. n_ticks - 1`` of the offline loop (module doc). Returns
    ``(status, tick, skipped)``. ``ground_truth``: evaluate the true disturbance ``d`` of
    every tick (two more model evaluations a tick; ``rec``'s ``d`` is left unwritten
    without it).

    ``mocap``: ``(true_model, tip_sigma (1,), base_in_world (4, 4), markers (S, 4, 4),
    position_noise, rotation_noise, drop_probability)``;
    ``estimator``: ``(seg_int, seg_f, world_to_base, marker_inv, ik_iterations, kind,
    kalman_tuning, savgol_unit_weights, savgol_degree, savgol_tolerance, savgol_times0,
    savgol_last_dt0)``;
    ``stack``: ``(idx, model, obs_gains, obs_phi, obs_substeps, law, P)``;
    ``mapper``: ``(tau_bounds, s_idx, s_coef, p_idx, p_val, zero_act, in_bounds, base_sub,
    parent, idle)``;
    ``plant``: ``(model, A, internal_dt, rk4, bounds, lag, rate, noise_std, dist_kind,
    dist_params, table, dl_index, rest_length, arm_A)`` (:func:`plant_advance`; ``arm_A`` the
    true arm's actuation matrix, for the applied ``tau`` of the ground truth);
    ``state``: ``(q, qd, p, reg_pending, command)`` of the plant, updated in place;
    ``reference``: ``(q_d, qd_d, qdd_d)`` (n_ticks, nc);
    ``rec``: the output series ``(q, q_full, q_meas, qd, qd_est, d, d_hat, u, u_c, tau,
    pressure_cmd, pressure_meas, zeta, saturated, mocap_poses, mocap_valid, q_full_meas,
    qd_full_est, vented)`` (the frames only written when ``record_frames``)."""
    (true_model, tip_sigma, base_in_world, markers, pos_noise, rot_noise, drop_p) = mocap
    (seg_int, seg_f, world_to_base, marker_inv, ik_iterations, vel_kind, tuning,
     sg_weights, sg_degree, sg_tolerance, sg_times0, sg_last_dt0) = estimator
    (idx, ctl_model, obs_gains, obs_phi, obs_substeps, law, P) = stack
    (tau_bounds, s_idx, s_coef, p_idx, p_val, zero_act, in_bounds, base_sub, parent,
     idle) = mapper
    A_arm = plant[13]
    dist_kind = plant[8]
    dist_params = plant[9]
    q, qd, p, reg_pending, command = state
    q_d_all, qd_d_all, qdd_d_all = reference
    (r_q, r_q_full, r_q_meas, r_qd, r_qd_est, r_d, r_d_hat, r_u, r_u_c, r_tau,
     r_p_cmd, r_p_meas, r_zeta, r_sat, r_poses, r_valid, r_q_full_meas, r_qd_full_est,
     r_vented) = rec

    n = q.shape[0]                     # plant coordinates (the nominal arm's too)
    nc = idx.shape[0]
    m = p.shape[0]
    S = markers.shape[0]
    W = sg_weights.shape[0]

    # mocap
    q_row = np.empty((1, n))
    fk = np.empty((1, S, 1, 4, 4))
    poses = np.empty((S, 4, 4))
    pose_tmp = np.empty((4, 4))
    valid = np.empty(S, dtype=np.bool_)
    dp = np.empty((S if pos_noise > 0.0 else 0, 3))
    w = np.empty((S if rot_noise > 0.0 else 0, 3))
    # estimator. Flags and counters handed to kernels start typed as they are later (bool,
    # int64), not as literals: numba would compile each callee once more for the literal
    # (the Python callers, the nodes, pass bools and ints too)
    have_stamp = bool(False)
    stamp = 0.0
    have_velocity = False
    q_est = np.empty(n)
    q_hint = np.empty(n)
    residual = np.empty(S)
    qd_est = np.empty(n)
    x = np.zeros((3, n))
    x_new = np.empty((3, n))
    samples = np.empty((W, n))
    samples_new = np.empty((W, n))
    times = np.empty(W)
    times_new = np.empty(W)
    sg_qd = np.zeros(n)
    exact_left = np.int64(0)
    last_dt = sg_last_dt0
    pending_dt = 0.0
    # control stack
    q_c = np.empty(nc)
    qd_c = np.empty(nc)
    B = np.empty((nc, nc))
    Cqd = np.empty(nc)
    G = np.empty(nc)
    Kq = np.empty(nc)
    Dqd = np.empty(nc)
    F = np.empty(nc)
    ctl_work = model_work(nc)           # the controlled model's scratch, every tick
    obs_prev = np.zeros((4, nc))
    obs_next = np.empty((4, nc))
    obs_first = bool(True)
    u_applied = np.zeros(nc)
    law_state = np.zeros(nc)
    out = np.empty((8, nc))
    saturated = np.empty(nc, dtype=np.bool_)
    zeta_used = np.zeros(nc)
    have_control = False
    last_control_t = 0.0
    # mapper and the command queue (apply time, command), oldest first
    t_sub = np.empty(nc)
    clip_inputs = bool(True)            # the mapper clips to the input bounds
    p_sub = np.empty(base_sub.shape[0])
    queue_t = np.empty(n_ticks)
    queue_cmd = np.empty((n_ticks, m))
    head = 0
    tail = 0
    # ground truth
    tau_full = np.empty(n)
    qdd_true = np.empty(n)
    q_i = np.empty(nc)
    qd_i = np.empty(nc)
    Bn = np.empty((nc, nc))
    Fn = np.empty(nc)
    tau_i = np.empty(nc)
    solved = np.empty(nc)
    p_meas = np.empty(m)
    info = np.empty(2)
    plant_t = 0.0
    skipped = 0

    for k in range(n_ticks):
        t = k * dt
        for i in range(nc):
            r_q[k, i] = q[idx[i]]
            r_qd[k, i] = qd[idx[i]]
        for i in range(n):
            r_q_full[k, i] = q[i]
        # 1. mocap frame of the true arm
        for i in range(n):
            q_row[0, i] = q[i]
        frames(true_model, q_row, tip_sigma, fk)
        for i in range(S):                     # numpy's base @ tips @ markers (dgemm)
            np.dot(base_in_world, fk[0, i, 0], pose_tmp)
            np.dot(pose_tmp, markers[i], poses[i])
        if pos_noise > 0.0:
            for i in range(S):
                for c in range(3):
                    dp[i, c] = rng.normal(0.0, pos_noise)
        if rot_noise > 0.0:
            for i in range(S):
                for c in range(3):
                    w[i, c] = rng.normal(0.0, rot_noise)
        if pos_noise > 0.0 or rot_noise > 0.0:
            perturb_poses(poses, dp, w)
        if drop_p > 0.0:
            for i in range(S):
                valid[i] = rng.random() >= drop_p
        else:
            for i in range(S):
                valid[i] = True
        # 2. IK + velocity
        complete = True
        for i in range(S):
            if not valid[i]:
                complete = False
        if complete:
            for i in range(S):
                for r in range(4):
                    for c in range(4):
                        if not math.isfinite(poses[i, r, c]):
                            complete = False
        accepted = complete and (not have_stamp or t > stamp)
        if accepted:
            mocap_inverse_kinematics(seg_int, seg_f, world_to_base, marker_inv, poses,
                                     ik_iterations, q_hint if have_stamp else q_est,
                                     have_stamp, q_est, residual)
            if not have_velocity:
                for i in range(n):
                    if not math.isfinite(q_est[i]):
                        return STATUS_VELOCITY, k, skipped
                if vel_kind == VEL_KALMAN:
                    for i in range(n):
                        x[0, i] = q_est[i]
                        x[1, i] = 0.0
                        x[2, i] = 0.0
                else:
                    for r in range(W):
                        times[r] = sg_times0[r]
                        for i in range(n):
                            samples[r, i] = q_est[i]
                    for i in range(n):
                        sg_qd[i] = 0.0
                    exact_left = np.int64(0)
                    last_dt = sg_last_dt0
                pending_dt = 0.0
                have_velocity = True
                for i in range(n):
                    qd_est[i] = 0.0
            else:
                dt_v = t - stamp
                if vel_kind == VEL_KALMAN:
                    if kalman_update(x, q_est, dt_v + pending_dt, tuning, x_new):
                        x, x_new = x_new, x
                        pending_dt = 0.0
                    else:
                        pending_dt = pending_dt + dt_v
                    for i in range(n):
                        qd_est[i] = x[1, i]
                else:
                    total = dt_v + pending_dt
                    left = savgol_update(samples, times, q_est, total, last_dt, exact_left,
                                         sg_tolerance, sg_weights, sg_degree, samples_new,
                                         times_new, qd_est)
                    if left == -1:
                        pending_dt = pending_dt + dt_v
                        for i in range(n):
                            qd_est[i] = sg_qd[i]
                    elif left < 0:
                        return STATUS_VELOCITY, k, skipped
                    else:
                        samples, samples_new = samples_new, samples
                        times, times_new = times_new, times
                        exact_left = left
                        last_dt = total
                        pending_dt = 0.0
                        for i in range(n):
                            sg_qd[i] = qd_est[i]
            stamp = t
            have_stamp = True
            for i in range(n):
                q_hint[i] = q_est[i]
        # 3. control stack
        for i in range(nc):
            zeta_used[i] = 0.0
        vented = False
        q_d = q_d_all[k]
        qd_d = qd_d_all[k]
        qdd_d = qdd_d_all[k]
        if not accepted:
            skipped += 1
        else:
            for i in range(nc):
                q_c[i] = q_est[idx[i]]
                qd_c[i] = qd_est[idx[i]]
            ctl_dt = t - last_control_t if have_control else dt
            last_control_t = t
            have_control = True
            if not (math.isfinite(ctl_dt) and ctl_dt > 0.0):
                return STATUS_DT, k, skipped
            if not terms_in(ctl_model, q_c, qd_c, B, Cqd, G, Kq, Dqd, F, ctl_work):
                return STATUS_TERMS, k, skipped
            if observer_step(obs_gains, obs_phi, obs_substeps, ctl_dt, qd_c, F, u_applied,
                             obs_prev, obs_first, obs_next) != 0:
                return STATUS_OBSERVER, k, skipped
            obs_prev, obs_next = obs_next, obs_prev
            obs_first = False
            d_hat = obs_prev[1]
            if law == LAW_DOSMC:
                for i in range(nc):
                    zeta_used[i] = law_state[i]
                code = dosmc_step_box(P, ctl_dt, q_c, qd_c, q_d, qd_d, qdd_d, F, d_hat,
                                      law_state, B, out, saturated)
                if code >= 0 and code & STATE_UPDATED:
                    for i in range(nc):
                        law_state[i] = out[OUT_STATE, i]
            elif law == LAW_GC_PID:
                code = gc_pid_step_box(P, ctl_dt, q_c, qd_c, q_d, qd_d, G, Kq, law_state, B,
                                       out, saturated)
                if code >= 0:
                    for i in range(nc):
                        law_state[i] = out[OUT_STATE, i]
            else:
                code = ismc_step_box(P, ctl_dt, q_c, qd_c, q_d, qd_d, qdd_d, F, law_state,
                                     B, out, saturated)
                if code >= 0:
                    for i in range(nc):
                        law_state[i] = out[OUT_STATE, i]
            if code < 0:
                return STATUS_LAW, k, skipped
            row = OUT_U if code & SATURATED else OUT_U_C
            for i in range(nc):
                u_applied[i] = out[row, i]
            # 4. pressure mapping, queued for the arrival time
            cmd = queue_cmd[tail]
            if structured_inputs(out[OUT_TAU], base_sub, tau_bounds, s_idx, s_coef, p_idx,
                                 p_val, zero_act, in_bounds, clip_inputs, t_sub, p_sub) == -1:
                vented = True
                for j in range(m):
                    cmd[j] = 0.0
            else:
                for j in range(m):
                    cmd[j] = idle[j]
                for j in range(parent.shape[0]):
                    cmd[parent[j]] = p_sub[j]
            queue_t[tail] = t + latency
            tail += 1
        # 5. ground truth d_true at t_k on the controlled coordinates
        # (the plant's A @ p as SimulatedPlant.accelerations forms it, the arm's A @ p as
        # run_closed_loop does: numpy's dgemv digits, by np.dot, for either layout)
        if ground_truth:
            np.dot(plant[1], p, tau_full)
            if not _pk.true_accelerations(plant[0], q, qd, tau_full, t, dist_kind, dist_params,
                                          qdd_true):
                return STATUS_GROUND_TRUTH, k, skipped
            np.dot(A_arm, p, tau_full)
            for i in range(nc):
                q_i[i] = q[idx[i]]
                qd_i[i] = qd[idx[i]]
                tau_i[i] = tau_full[idx[i]]
            if not terms_in(ctl_model, q_i, qd_i, Bn, Cqd, G, Kq, Dqd, Fn, ctl_work):
                return STATUS_GROUND_TRUTH, k, skipped
            if not lu_solve_vector(Bn, tau_i, solved):
                return STATUS_GROUND_TRUTH, k, skipped
            for i in range(nc):
                r_d[k, i] = qdd_true[idx[i]] - Fn[i] - solved[i]
        # 6. the plant to t_{k+1}, switching commands as they arrive
        t_next = (k + 1) * dt
        while head < tail and queue_t[head] < t_next - 1e-12:
            until = max(queue_t[head], plant_t)
            status = plant_advance(plant, q, qd, p, reg_pending, plant_t, until, command,
                                   rng, p_meas, info)
            if status != _pk.OK:
                return STATUS_PLANT, k, skipped
            plant_t = until
            for j in range(m):
                command[j] = queue_cmd[head, j]
            head += 1
        status = plant_advance(plant, q, qd, p, reg_pending, plant_t, t_next, command, rng,
                               p_meas, info)
        if status != _pk.OK:
            return STATUS_PLANT, k, skipped
        plant_t = t_next
        # records
        for i in range(nc):
            r_d_hat[k, i] = obs_prev[1, i]
            r_u[k, i] = u_applied[i]
            r_zeta[k, i] = zeta_used[i]
            if accepted:
                r_q_meas[k, i] = q_est[idx[i]]
                r_qd_est[k, i] = qd_est[idx[i]]
                r_u_c[k, i] = out[OUT_U_C, i]
                r_tau[k, i] = out[OUT_TAU, i]
                r_sat[k, i] = saturated[i]
            else:
                r_q_meas[k, i] = np.nan
                r_qd_est[k, i] = np.nan
                r_u_c[k, i] = np.nan
                r_tau[k, i] = np.nan
                r_sat[k, i] = False
        for j in range(m):
            r_p_cmd[k, j] = command[j]
            r_p_meas[k, j] = p_meas[j]
        if record_frames:
            r_poses[k] = poses
            for i in range(S):
                r_valid[k, i] = valid[i]
            for i in range(n):
                r_q_full_meas[k, i] = q_est[i] if accepted else np.nan
                r_qd_full_est[k, i] = qd_est[i] if accepted else np.nan
            r_vented[k] = accepted and vented
    return STATUS_OK, n_ticks, skipped
