"""The fused SRB step: `MotionEnv.step` on the SRB backend as two pure functions of tensors that torch.compile
(`MotionEnvConfig.compile`, `compile_after`) turns into a few fused C++ loops (docs/srb.md "Speed").

`FusedSRBStep.pre` computes steps 1-7 of the step (command, the SRB control period with its non-finite guard,
rewards, tracker, termination, success, episode metrics) and `FusedSRBStep.post` step 8 (every environment goes
through the reset arithmetic and `torch.where` keeps the result where an episode ended, then the observations).
Between them the only eager work is the plan-table lookups and, for the environments that ended, drawing their
reset noise, restarts and commands with the same generator calls in the same order as the generic step, so both
paths consume one random stream and their episodes stay in step (tests/test_env.py compares them).

It is `MotionEnv`'s companion, not a second task: it runs the env's own pure pieces of the generic step
(`_command`, `_evaluate`, `_observe_groups`, fed the plan rows looked up here), so the two paths share their
arithmetic, and it keeps the env's per-environment buffers in component-first storage (`component_first`). The
body state stays in the backend, read and written as `SRBComponents` (`SRBSim.components`,
`SRBSim.set_components`), so every other tool sees the SRB as after a generic step.
"""

from __future__ import annotations

from typing import Any

import torch

from mhit_core.actions import ACTION_DIM
from mhit_core.compiling import maybe_compile
from mhit_core.srb.dynamics import c_exp, c_mm, mtv_rel
from mhit_core.srb.sim import SRBComponents
from mhit_core.state import BodyInit, BodyState, LegCommand


def component_first(x: torch.Tensor) -> torch.Tensor:
    """The same tensor stored component-first: the environment index innermost in memory (an (N, 4, 3) view of
    a contiguous (3, 4, N) tensor). The compiled step then vectorises its loops over environments, 16 at a time,
    instead of over the 3 or 4 components of a row (masked vectors, ~10x slower); eager code sees the same
    values and shapes."""
    dims = tuple(range(x.dim() - 1, -1, -1))
    return x.permute(dims).contiguous().permute(dims)


_cf = component_first


class FusedSRBStep:
    """The fused step of one `MotionEnv` on an `SRBSim` (`env`; the env holds it as `env.fused_step`).

    Made at construction (`compile`, or `MotionEnv(..., fused=True)`, which runs the two functions eagerly) or
    mid-run (`compile_after`: the two paths compute the same step, so a run continues seamlessly). Making it moves
    the env's per-environment buffers to component-first storage and makes every state tensor a plain tensor
    (it may be an inference tensor after eager steps under torch.inference_mode), so the compiled graphs see one
    kind of input."""

    def __init__(self, env: Any, compile: bool) -> None:
        self.env = env
        n, dev = env.num_envs, env.device
        tb = env.tables
        kf = tb.keyframe
        self.plan_t = torch.cat(
            [
                tb.stance.float(),
                tb.swing_s,
                kf.float().unsqueeze(-1),
                tb.kf_pos.index_select(0, kf),
                tb.kf_rot.index_select(0, kf).reshape(-1, 9),
                tb.kf_mask.index_select(0, kf).float(),
                tb.air.float().unsqueeze(-1),
                tb.landing.float().unsqueeze(-1),
            ],
            dim=-1,
        ).T.contiguous()  # (26, P): one column per plan row
        with torch.inference_mode(False):
            # component-first storage behind the environment-first shapes (see `component_first`)
            env.commands, env.prev_stance = _cf(env.commands), _cf(env.prev_stance)
            env.liftoff_world, env.liftoff_base = _cf(env.liftoff_world), _cf(env.liftoff_base)
            env.episode_length_buf = env.episode_length_buf.clone()
            b, tr = env.backend, env.tracker
            b.clone_state()
            tr.rotation, tr.steps, tr.ori_steps = tr.rotation.clone(), tr.steps.clone(), tr.ori_steps.clone()
            tr.flight = tr.flight.clone()
            tr.trunk_contact, tr.wall_contact = tr.trunk_contact.clone(), tr.wall_contact.clone()
            tr.sums = {k: v.clone() for k, v in tr.sums.items()}
            init = env.motion.initial_state(n, dev)
            self.init_all = BodyInit(*(_cf(t) for t in (init.pos, init.rot, init.lin_vel, init.ang_vel)))
            # no environment restarts (distinct tensors: an input passed twice would specialise the graph)
            self.no_reset = (
                torch.zeros(n, dtype=torch.bool, device=dev),
                torch.zeros(12, n, device=dev).T,
                torch.zeros(3, n, device=dev).T,
                self.mid_dense(None),
            )
            if compile:
                # Fill the motion's lazily built constants eagerly (wall.py `_kf_cache`): written during the first
                # traced call they would make the graph recompile on the second. `_command` is pure otherwise.
                env._command(
                    torch.zeros(n, ACTION_DIM, device=dev), env.episode_length_buf, b.state(),
                    env.prev_stance, env.liftoff_world, env.liftoff_base, env.commands,
                )  # fmt: skip
                b.clear_state_cache()
        self._rows_cache: tuple | None = None
        self._pre_fn = maybe_compile(self.pre, compile, fullgraph=True)
        self._post_fn = maybe_compile(self.post, compile, fullgraph=True)

    # -- plan lookup --------------------------------------------------------------------------------------

    def plan_rows(self, step: torch.Tensor) -> dict[str, torch.Tensor]:
        """The plan lookups for `step`, done eagerly: one index_select of the packed, transposed plan table
        (`plan_t`, keyframe targets resolved per row) and one of the phase table. Inside a compiled graph a
        lookup is a gather with bounds checks repeated in every loop that reads it (a keyframe target is a gather
        of a gather). Cached for the step tensor it was made for (the next step starts from it)."""
        key = (
            None if step.is_inference() else (id(step), step._version)
        )  # (inference tensors have no version)
        if key is not None and self._rows_cache is not None and self._rows_cache[0] == key:
            return self._rows_cache[1]
        env = self.env
        row = env._row(step)
        p = env.tables.period_steps
        prow = row if env.periodic else step.clamp(max=p)  # `MotionEnv._phase_at`
        rows = {
            "row": row,
            "v": self.plan_t.index_select(1, row),
            "phase": env.tables.phase.index_select(0, prow),
        }
        self._rows_cache = (key, rows, step)  # (keeps `step` alive: its id stays its own)
        return rows

    def forget_rows(self) -> None:
        """Drop the cached plan rows (the env's step counters were replaced, e.g. by `load_state_dict`)."""
        self._rows_cache = None

    @staticmethod
    def unpack_rows(rows: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """`plan_rows` as the named tables `MotionEnv._take` reads (component-first views, inside the compiled
        graph)."""
        v = rows["v"]
        n = v.shape[1]
        return {
            "row": rows["row"], "phase": rows["phase"], "stance": v[0:4].T > 0.5, "swing_s": v[4:8].T,
            "keyframe": v[8].long(), "kf_pos": v[9:12].T, "kf_rot": v[12:21].reshape(3, 3, n).permute(2, 0, 1),
            "kf_mask": v[21:24].T > 0.5, "air": v[24] > 0.5, "landing": v[25] > 0.5,
        }  # fmt: skip

    # -- the step -----------------------------------------------------------------------------------------

    def step(self, actions: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor, dict]:
        """`MotionEnv.step` (after its step count), the same outputs."""
        env = self.env
        b = env.backend
        a = actions.to(env.device)
        # Always the same autograd mode and plain (non-inference) tensors in and out: one graph whether the caller
        # steps under torch.inference_mode (the trainer's rollout) or not (tests, tools), and state tensors that
        # stay writable everywhere.
        with torch.inference_mode(False), torch.no_grad():
            out = self._pre_fn(
                a.clone() if a.is_inference() else a, b.components(), b.external_wrench, env.episode_length_buf,
                env.prev_stance, env.liftoff_world, env.liftoff_base, env.commands,
                self.plan_rows(env.episode_length_buf),
            )  # fmt: skip
            comps, nonfinite, n_bad, env.prev_stance, env.liftoff_world, env.liftoff_base, step = out[:7]
            reward, terms, terminated, time_outs, done, success, metrics = out[7:]
            b.set_components(comps, nonfinite)
            n_bad = int(n_bad)
            env.nonfinite_total += n_bad
            b.nonfinite_total += n_bad
            if env.mid_starts > 0:
                success = success & env.full_episode
            info = env._info(terms, time_outs, terminated, success, done, nonfinite, n_bad)
            ids = done.nonzero().squeeze(-1)
            n = int(ids.numel())
            if n > 0:
                info["episode_metrics"] = metrics
                n_all, dev = env.num_envs, env.device
                raw = torch.zeros(12, n_all, device=dev).index_copy_(1, ids, env._draw_init_noise(n).T).T
                mid = self.mid_dense(ids)  # drawn after the noise and before the commands, as `_reset_ids`
                cmd = env.motion.sample_commands(n, dev, env.generator).to(env.commands.dtype)
                cmd = torch.zeros(3, n_all, device=dev).index_copy_(1, ids, cmd.T).T
                if mid is not None:
                    step = torch.where(mid[0], mid[6], step)
                    env.full_episode = torch.where(done, ~mid[0], env.full_episode)
                obs = self.finish(step, done, raw, cmd, mid)
            else:
                obs = self.finish(step, *self.no_reset)
        return obs, reward, done, info

    def observe(self) -> dict[str, torch.Tensor]:
        """The observations of the current state (no environment restarts): `MotionEnv._observe`."""
        return self.finish(self.env.episode_length_buf, *self.no_reset)

    def mid_dense(self, ids: torch.Tensor | None) -> tuple[torch.Tensor, ...] | None:
        """The mid-motion restarts of the resetting environments `ids` (None: none reset) as dense (N, ...)
        tensors for `post`: (pick, pos, rot, lin_vel, ang_vel, stance of the step before, start step). None when
        the run has no mid-starts (the graph then has no such inputs)."""
        env = self.env
        if env.mid_starts <= 0.0:
            return None
        n_all, dev = env.num_envs, env.device
        pick = torch.zeros(n_all, dtype=torch.bool, device=dev)
        start = torch.zeros(n_all, dtype=torch.long, device=dev)
        pos, lin, ang = (torch.zeros(3, n_all, device=dev).T for _ in range(3))
        rot = torch.eye(3, device=dev).expand(n_all, 3, 3).contiguous()
        before = torch.ones(4, n_all, dtype=torch.bool, device=dev).T
        if ids is not None:
            drawn = env._draw_mid_starts(int(ids.numel()))
            if drawn is not None:
                p, (steps, st) = drawn
                pick = pick.index_copy(0, ids, p)
                start = start.index_copy(0, ids, torch.where(p, steps, 0))
                pos = pos.index_copy(0, ids, st.pos.to(pos.dtype))
                rot = rot.index_copy(0, ids, st.rot.to(rot.dtype))
                lin = lin.index_copy(0, ids, st.lin_vel.to(lin.dtype))
                ang = ang.index_copy(0, ids, st.ang_vel.to(ang.dtype))
                prev = env._take("stance", env._row((steps - 1).clamp(min=0)))
                before = before.index_copy(0, ids, torch.where(p[:, None], prev, True))
        return pick, _cf(pos), _cf(rot), _cf(lin), _cf(ang), _cf(before), start

    def init_components(self, raw: torch.Tensor) -> BodyInit:
        """`MotionEnv._init_from_noise(initial state of all N, raw)` in component form (Rodrigues and the rotation
        product written out per entry; the same values up to float rounding), as environment-first views."""
        z, init = self.env.cfg.init_noise, self.init_all
        rw = raw.T  # (12, N), contiguous

        def u(k: int, scale: float) -> list[torch.Tensor]:
            return [(2.0 * rw[3 * k + i] - 1.0) * scale for i in range(3)]

        r0 = [list(row.unbind(0)) for row in init.rot.permute(1, 2, 0).unbind(0)]
        rot = c_mm(c_exp(u(0, z.rot)), r0)
        stack = torch.stack

        def plus(x: torch.Tensor, k: int, scale: float) -> torch.Tensor:
            return stack([a + b for a, b in zip(x.T.unbind(0), u(k, scale), strict=True)]).T

        return BodyInit(
            pos=plus(init.pos, 1, z.pos),
            rot=stack([stack(row) for row in rot]).permute(2, 0, 1),
            lin_vel=plus(init.lin_vel, 2, z.lin_vel),
            ang_vel=plus(init.ang_vel, 3, z.ang_vel),
        )

    def finish(
        self,
        step: torch.Tensor,
        done: torch.Tensor,
        raw: torch.Tensor,
        cmd: torch.Tensor,
        mid: tuple[torch.Tensor, ...] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Step 8 (`post`) and the bookkeeping around it; `step`: the step counters after the reset."""
        env = self.env
        b = env.backend
        with torch.inference_mode(False), torch.no_grad():
            out = self._post_fn(
                done, raw, cmd, b.components(), step, env.commands, env.prev_stance, env.liftoff_world,
                env.liftoff_base, self.plan_rows(step), mid,
            )  # fmt: skip
        comps, env.episode_length_buf, env.commands, env.prev_stance = out[:4]
        env.liftoff_world, env.liftoff_base, env.phase, pol, crit = out[4:]
        b.set_components(comps, b.nonfinite)
        env._obs = {"policy": pol, "critic": crit}
        return env._obs

    # -- the two graphs -----------------------------------------------------------------------------------

    def pre(
        self,
        actions: torch.Tensor,
        comps: SRBComponents,
        ext: torch.Tensor,
        step: torch.Tensor,
        prev_stance: torch.Tensor,
        liftoff_world: torch.Tensor,
        liftoff_base: torch.Tensor,
        commands: torch.Tensor,
        rows: dict[str, torch.Tensor],
    ) -> tuple:
        """Steps 1-7 of `step` as one function of tensors (the tracker's sums are replaced, not updated in place).
        Returns the step counters after the step's resets (0 where an episode ended)."""
        env = self.env
        b = env.backend
        rows = self.unpack_rows(rows)
        actions = torch.nan_to_num(actions.to(torch.float32), nan=0.0, posinf=0.0, neginf=0.0)
        s0 = b.state_view(comps, b.nonfinite)
        stance, grf, residual, target, liftoff_world, liftoff_base = env._command(
            actions, step, s0, prev_stance, liftoff_world, liftoff_base, commands, None, rows
        )
        comps, bad = b.step_tensors(comps, LegCommand(stance=stance, grf=grf, foot_target=target), ext)
        s1 = b.state_view(comps, bad)
        reward, terms, track, terminated, time_outs = env._evaluate(s1, grf, residual, step, commands, rows)
        self.track_replace(track, s1)
        done = terminated | time_outs
        success = env.motion.success(s1, env.tracker) & time_outs
        metrics = env.tracker.metrics()
        return (
            comps, bad, bad.sum(), _cf(stance), _cf(liftoff_world), _cf(liftoff_base),
            torch.where(done, 0, step + 1), reward, terms, terminated, time_outs, done, success, metrics,
        )  # fmt: skip

    def post(
        self,
        done: torch.Tensor,
        raw: torch.Tensor,
        cmd: torch.Tensor,
        comps: SRBComponents,
        step: torch.Tensor,
        commands: torch.Tensor,
        prev_stance: torch.Tensor,
        liftoff_world: torch.Tensor,
        liftoff_base: torch.Tensor,
        rows: dict[str, torch.Tensor],
        mid: tuple[torch.Tensor, ...] | None = None,
    ) -> tuple:
        """Step 8 as one function of tensors: the environments where `done` restart (`raw`: their noise draws,
        `cmd`: their new commands, both dense over N; `step` already their start step there; `mid`: the
        mid-motion restarts, `mid_dense`), then the observations of every environment (`rows`: the plan rows
        of `step`)."""
        env = self.env
        b = env.backend
        rows = self.unpack_rows(rows)
        init = self.init_components(raw)
        d1, d2 = done.unsqueeze(-1), done[:, None, None]
        if mid is None:
            prev_stance = prev_stance | d1
        else:
            pick, pos, rot, lin, ang, before, _ = mid
            p1, p3 = pick.unsqueeze(-1), pick[:, None, None]
            init = BodyInit(
                pos=torch.where(p1, pos, init.pos), rot=torch.where(p3, rot, init.rot),
                lin_vel=torch.where(p1, lin, init.lin_vel), ang_vel=torch.where(p1, ang, init.ang_vel),
            )  # fmt: skip
            prev_stance = torch.where(d1, before, prev_stance)
        comps = b.reset_where(done, b.reset_values_c(init), comps)
        commands = torch.where(d1, cmd, commands)
        s = b.state_view(comps, b.nonfinite)
        feet = s.feet.to(liftoff_world.dtype)
        liftoff_world = torch.where(d2, feet, liftoff_world)
        liftoff_base = torch.where(d2, mtv_rel(s.rot, s.feet, s.pos).float(), liftoff_base)
        tr = env.tracker
        tr.rotation = torch.where(done, 0.0, tr.rotation)
        tr.sums = {k: torch.where(done, 0.0, v) for k, v in tr.sums.items()}
        tr.steps = torch.where(done, 0.0, tr.steps)
        tr.ori_steps = torch.where(done, 0.0, tr.ori_steps)
        tr.flight = torch.where(done, 0.0, tr.flight)
        tr.trunk_contact = tr.trunk_contact & ~done
        tr.wall_contact = tr.wall_contact & ~done
        phase, pol, crit = env._observe_groups(s, step, commands, rows)
        return (
            comps,
            step,
            _cf(commands),
            _cf(prev_stance),
            _cf(liftoff_world),
            _cf(liftoff_base),
            phase,
            pol,
            crit,
        )

    def track_replace(self, track: dict[str, torch.Tensor], s: BodyState) -> None:
        """`MotionEnv._apply_track` with new tensors instead of in-place updates (inside a compiled graph)."""
        tr = self.env.tracker
        tr.rotation = tr.rotation + track["rotation"]
        tr.ori_steps = tr.ori_steps + track["ori_steps"]
        tr.sums = {k: (v + track[k] if k in track else v) for k, v in tr.sums.items()}
        tr.steps = tr.steps + 1.0
        tr.flight = track.get("flight", tr.flight)
        tr.trunk_contact = tr.trunk_contact | s.trunk_contact.to(torch.bool)
        if "wall_touch" in track:
            tr.wall_contact = tr.wall_contact | track["wall_touch"]


__all__ = ["FusedSRBStep", "component_first"]
