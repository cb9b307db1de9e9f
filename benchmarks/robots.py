"""SerialArm (any serial arm from its URDF): agreement with Pinocchio and MuJoCo, and speed beside Pinocchio.

    python benchmarks/robots.py [--part agreement|speed|one_arm|all] [--threads 1 2]
                                [--sizes 1 64 4096 16384 65536] [--quick]
                                [--out benchmarks/results/robots.json]

Agreement: every shipped robot at 100 random states (float64): worst relative error (max |ours - ref| /
max |ref| per state) of M(q), inverse dynamics (RNEA) and forward dynamics against Pinocchio (reduced
model, off-chain joints locked at 0) and of M and inverse dynamics against MuJoCo (mj_fullM, mj_inverse;
armature, damping and friction loss 0, constraints off). The same checks as tests/test_serial_*.py.

Speed: one RK4 step of the Panda (tau and tau_d held) for B arms with ``SerialArm.step`` (float32 and
float64; the generated tensor code, and beside it the eager kernels on an arm with ``tensor_codegen =
False``), beside a Pinocchio RK4 loop in the same process (``pin.aba`` per stage, one arm at a
time, the loop over 256 arms: its arm-steps/s do not depend on B). Samples of ours and the loop alternate
and the best sample is reported (the least disturbed by other load; the JSON keeps the medians and the load
average). One-arm 1 kHz loop (also alone: ``--part one_arm``): the two float paths of
``SerialArm.float_functions()`` (what ``simulate`` uses for one arm: the code generated from the ``rbd``
kernels, and RK4 with pin.aba per stage, the default when Pinocchio is installed) and the tensor ``step`` at
B = 1, beside a plain Pinocchio RK4 step written in Python; and the size and generation time of each
robot's generated code. Memory per arm: the peak resident-set growth of the largest batch divided by B.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import time

import numpy as np
import torch

from afnc_torch import SerialArm, jsonio
from afnc_torch.plants import ROBOTS, robot_path


def random_states(arm, batch, seed=0, speed=1.0):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([max(v, -np.pi) for v in arm.limits.lower], dtype=torch.float64)
    hi = torch.tensor([min(v, np.pi) for v in arm.limits.upper], dtype=torch.float64)
    q = lo + (hi - lo) * torch.rand(batch, arm.dof, generator=g, dtype=torch.float64)
    qd = speed * (2 * torch.rand(batch, arm.dof, generator=g, dtype=torch.float64) - 1)
    qdd = 5.0 * torch.randn(batch, arm.dof, generator=g, dtype=torch.float64)
    tau = 5.0 * torch.randn(batch, arm.dof, generator=g, dtype=torch.float64)
    return q, qd, qdd, tau


def rel(a, b) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


# ---- agreement -------------------------------------------------------------------------------------------
def agreement(n: int = 100) -> list[dict]:
    import mujoco
    import pinocchio as pin

    rows = []
    for name in ROBOTS:
        arm = SerialArm.from_name(name)
        text = robot_path(name).read_text()
        q, qd, qdd, tau = random_states(arm, n, seed=1, speed=2.0)
        mass = arm.mass_matrix(q).numpy()
        inv = arm.inverse_dynamics(q, qd, qdd).numpy()
        acc = arm.acceleration(q, qd, tau).numpy()
        full = pin.buildModelFromXML(text)
        lock = [full.getJointId(j) for j in arm.locked_joints]
        model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        data = model.createData()
        mj = mujoco.MjModel.from_xml_string(text)
        mj.dof_damping[:] = mj.dof_armature[:] = mj.dof_frictionloss[:] = 0.0
        mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        mjd = mujoco.MjData(mj)
        qadr = [int(mj.joint(j).qposadr[0]) for j in arm.joint_names]
        vadr = [int(mj.joint(j).dofadr[0]) for j in arm.joint_names]
        err = dict.fromkeys(("pin_M", "pin_rnea", "pin_aba", "mujoco_M", "mujoco_inverse"), 0.0)
        for i in range(n):
            qi = []
            for k, jn in enumerate(arm.joint_names):
                nq = model.joints[model.getJointId(jn)].nq
                qi += [np.cos(q[i, k].item()), np.sin(q[i, k].item())] if nq == 2 else [q[i, k].item()]
            qi = np.array(qi)
            m_ref = pin.crba(model, data, qi)
            m_ref = np.triu(m_ref) + np.triu(m_ref, 1).T
            err["pin_M"] = max(err["pin_M"], rel(mass[i], m_ref))
            t_ref = pin.rnea(model, data, qi, qd[i].numpy(), qdd[i].numpy())
            err["pin_rnea"] = max(err["pin_rnea"], rel(inv[i], t_ref))
            a_ref = pin.aba(model, data, qi, qd[i].numpy(), tau[i].numpy())
            err["pin_aba"] = max(err["pin_aba"], rel(acc[i], a_ref))
            mjd.qpos[:] = mjd.qvel[:] = mjd.qacc[:] = 0.0
            mjd.qpos[qadr], mjd.qvel[vadr], mjd.qacc[vadr] = q[i].numpy(), qd[i].numpy(), qdd[i].numpy()
            mujoco.mj_inverse(mj, mjd)
            full_m = np.zeros((mj.nv, mj.nv))
            try:
                mujoco.mj_fullM(mj, mjd, full_m)
            except TypeError:
                mujoco.mj_fullM(mj, full_m, mjd.qM)
            err["mujoco_M"] = max(err["mujoco_M"], rel(mass[i], full_m[np.ix_(vadr, vadr)]))
            err["mujoco_inverse"] = max(err["mujoco_inverse"], rel(inv[i], mjd.qfrc_inverse[vadr]))
        rows.append(dict(robot=name, dof=arm.dof, states=n, **err))
        print(f"{name:>9} dof {arm.dof}  " + "  ".join(f"{k} {v:.1e}" for k, v in err.items()), flush=True)
    return rows


# ---- speed -----------------------------------------------------------------------------------------------
def pin_rk4_factory(model):
    import pinocchio as pin

    data = model.createData()
    aba = pin.aba

    def step(q, v, tau, dt):
        h = 0.5 * dt
        a1 = aba(model, data, q, v, tau)
        v2 = v + h * a1
        a2 = aba(model, data, q + h * v, v2, tau)
        v3 = v + h * a2
        a3 = aba(model, data, q + h * v2, v3, tau)
        v4 = v + dt * a3
        a4 = aba(model, data, q + dt * v3, v4, tau)
        s6 = dt / 6.0
        return q + s6 * (v + 2.0 * v2 + 2.0 * v3 + v4), v + s6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)

    return step


def best_of(fns, repeats: int, min_time: float) -> list[list[float]]:
    """Seconds per call of each fn, ``repeats`` samples each, the fns alternated sample by sample."""
    out = [[] for _ in fns]
    for fn in fns:
        fn()
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            n, t0 = 0, time.perf_counter()
            while True:
                fn()
                n += 1
                elapsed = time.perf_counter() - t0
                if elapsed >= min_time:
                    break
            out[i].append(elapsed / n)
    return out


def speed(sizes, threads_list, repeats, min_time) -> tuple[list[dict], list[dict], dict]:

    arm = SerialArm.from_name("panda")
    model = arm.pinocchio_model()  # the same placements and inertias (Pinocchio's ABA on our model)
    pin_step = pin_rk4_factory(model)
    dt = 1e-3
    loop_arms = 256
    q, qd, _, tau = random_states(arm, loop_arms, seed=2)
    qs, vs, ts = q.numpy(), qd.numpy(), tau.numpy()

    def pin_loop():
        for i in range(loop_arms):
            pin_step(qs[i], vs[i], ts[i], dt)

    eager_arm = SerialArm.from_name("panda")
    eager_arm.tensor_codegen = False  # the kernels run eagerly (the path before the generated tensor code)
    rows = []
    mem = {}
    for threads in threads_list:
        torch.set_num_threads(threads)
        for dtype in (torch.float32, torch.float64):
            for batch in sizes:
                q, qd, _, tau = random_states(arm, batch, seed=3)
                x = torch.cat([q, qd], -1).to(dtype)
                u = tau.to(dtype)
                tau_d = (0.1 * tau).to(dtype)
                rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                with torch.no_grad():

                    def ours(x=x, u=u, tau_d=tau_d):
                        return arm.step(x, u, 0.0, dt, tau_d)

                    def eager(x=x, u=u, tau_d=tau_d):
                        return eager_arm.step(x, u, 0.0, dt, tau_d)

                    reps = max(2, repeats if batch <= 16384 else repeats // 3)
                    t_ours, t_pin, t_eager = best_of([ours, pin_loop, eager], reps, min_time)
                if batch == max(sizes):
                    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0
                    mem[f"{str(dtype).removeprefix('torch.')}_threads{threads}"] = grown * 1024 / batch
                ours_rate = batch / min(t_ours)
                pin_rate = loop_arms / min(t_pin)
                row = dict(
                    threads=threads, dtype=str(dtype).removeprefix("torch."), batch=batch,
                    ours_ms=min(t_ours) * 1e3, ours_median_ms=statistics.median(t_ours) * 1e3,
                    ours_arm_steps_per_s=ours_rate, pin_loop_arm_steps_per_s=pin_rate,
                    pin_loop_median_arm_steps_per_s=loop_arms / statistics.median(t_pin),
                    speedup=ours_rate / pin_rate, eager_ms=min(t_eager) * 1e3,
                    eager_speedup=batch / min(t_eager) / pin_rate, loadavg=os.getloadavg(),
                )  # fmt: skip
                rows.append(row)
                print(f"threads {threads} {row['dtype']:>8} B={batch:>6}  ours {row['ours_ms']:9.2f} ms/step "
                      f"({ours_rate:9.3g} arm-steps/s)  pin loop {pin_rate:9.3g} arm-steps/s  "
                      f"x{row['speedup']:6.2f}  (eager kernels {row['eager_ms']:9.2f} ms, "
                      f"x{row['eager_speedup']:6.2f})  "
                      f"load {row['loadavg'][0]:.1f}", flush=True)  # fmt: skip
    one = one_arm(repeats, min_time)
    return rows, one, mem


def one_arm(repeats, min_time) -> list[dict]:
    """One Panda arm step (RK4, dt = 1 ms, 1 thread): the float paths of ``SerialArm.float_functions``
    (generated code; Pinocchio's ABA) beside a plain Pinocchio RK4 step from Python and the tensor step at
    B = 1, alternated in one process."""
    torch.set_num_threads(1)
    arm = SerialArm.from_name("panda")
    pin_step = pin_rk4_factory(arm.pinocchio_model())
    dt = 1e-3
    step_g, _ = arm.float_functions(float_backend="generated")
    step_p, _ = arm.float_functions(float_backend="pinocchio")
    q, qd, _, tau = random_states(arm, 1, seed=4)
    state, u = torch.cat([q, qd], -1), tau
    sl, ul = state[0].tolist(), u[0].tolist()
    qn, vn, tn = q[0].numpy(), qd[0].numpy(), tau[0].numpy()

    def generated():
        step_g(sl, ul, 0.0, dt)

    def float_pin():
        step_p(sl, ul, 0.0, dt)

    def pin_python():
        pin_step(qn, vn, tn, dt)

    def tensor_b1():
        with torch.no_grad():
            arm.step(state, u, 0.0, dt)

    times = best_of([generated, float_pin, pin_python, tensor_b1], repeats, min_time)
    paths = (
        "SerialArm.float_functions step (generated code)",
        "SerialArm.float_functions step (pin.aba)",
        "Pinocchio RK4 step from Python",
        "SerialArm.step, B = 1 tensors",
    )
    ref = min(times[2])
    one = [dict(path=p, us=min(t) * 1e6, median_us=statistics.median(t) * 1e6, vs_pinocchio=min(t) / ref,
                loadavg=os.getloadavg()) for p, t in zip(paths, times)]  # fmt: skip
    for r in one:
        print(f"one arm: {r['path']:<50} {r['us']:10.1f} us (median {r['median_us']:.1f}) "
              f"{r['vs_pinocchio']:6.2f}x Pinocchio  load {r['loadavg'][0]:.1f}")  # fmt: skip
    return one


def generation() -> list[dict]:
    """The generated forward dynamics of each shipped robot: size and the time to generate it (trace, emit,
    compile), and one evaluation on floats."""
    rows = []
    for name in ROBOTS:
        arm = SerialArm.from_name(name)
        gen = arm.generated_dynamics()
        q, qd, _, tau = random_states(arm, 1, seed=6)
        args = q[0].tolist(), qd[0].tolist(), tau[0].tolist()
        (t_acc,) = best_of([lambda args=args, acc=gen.acc: acc(*args)], 3, 0.05)
        rows.append(dict(robot=name, dof=arm.dof, lines=gen.lines, operations=gen.operations,
                         source_bytes=len(gen.source), generate_ms=gen.seconds * 1e3,
                         acc_us=min(t_acc) * 1e6))  # fmt: skip
        r = rows[-1]
        print(f"generated {name:>9}: {r['lines']} lines, {r['operations']} operations, "
              f"{r['source_bytes']} bytes, {r['generate_ms']:.1f} ms to generate, acc {r['acc_us']:.1f} us")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", default="all", choices=("agreement", "speed", "one_arm", "all"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 4096, 16384, 65536])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--quick", action="store_true", help="fewer, shorter samples")
    ap.add_argument("--out", default="benchmarks/results/robots.json")
    args = ap.parse_args(argv)
    repeats = 3 if args.quick else 7
    min_time = 0.05 if args.quick else 0.2
    out: dict = dict(meta=dict(
        torch=torch.__version__, machine=platform.machine(), processor=platform.processor(),
        cpu_count=os.cpu_count(), loadavg_start=os.getloadavg(), repeats=repeats, min_time=min_time,
    ))  # fmt: skip
    if args.part in ("agreement", "all"):
        out["agreement"] = agreement()
        print("\n| robot | dof | Pinocchio M | Pinocchio RNEA | Pinocchio ABA | MuJoCo M | MuJoCo inverse |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for r in out["agreement"]:
            print(
                f"| {r['robot']} | {r['dof']} | {r['pin_M']:.1e} | {r['pin_rnea']:.1e} | {r['pin_aba']:.1e} "
                f"| {r['mujoco_M']:.1e} | {r['mujoco_inverse']:.1e} |"
            )
    if args.part in ("speed", "all"):
        rows, one, mem = speed(args.sizes, args.threads, repeats, min_time)
        out.update(speed=rows, one_arm=one, bytes_per_arm_peak=mem)
        print(
            "\n| threads | dtype | B | ours ms/step | ours arm-steps/s | Pinocchio loop arm-steps/s | ratio |"
        )
        print("|---:|---|---:|---:|---:|---:|---:|")
        for r in rows:
            print(
                f"| {r['threads']} | {r['dtype']} | {r['batch']:,} | {r['ours_ms']:.2f} | "
                f"{r['ours_arm_steps_per_s']:.3g} | {r['pin_loop_arm_steps_per_s']:.3g} "
                f"| {r['speedup']:.2f}× |"
            )
        print(
            "\npeak memory per arm (bytes, RSS growth at the largest B):",
            {k: round(v) for k, v in mem.items()},
        )
    if args.part == "one_arm":
        out.update(generated=generation(), one_arm=one_arm(repeats, min_time))
    elif args.part in ("speed", "all"):
        out["generated"] = generation()
    out["meta"]["loadavg_end"] = os.getloadavg()
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    jsonio.write_json(args.out, out)
    print(f"\nwrote {args.out}; load average {out['meta']['loadavg_start']} -> {out['meta']['loadavg_end']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
