"""The training loop: a MotionEnv, rsl-rl-lib's PPO, and the run directory (paper Sec. III-B-4, IV-A).

rsl-rl-lib's `OnPolicyRunner` builds the algorithm and models from its `class_name` config (so methods plug in
their own PPO subclass or actor model without a fork), but its `learn()` is not used: its Logger prints to
stdout, writes git diffs and only saves through `log_dir`, and its resume repeats the last index. One
iteration here is the same explicit step order as `learn()` (rollout under inference mode, returns, update),
followed by what a service needs between iterations:

1. lambda (and through it the physics timestep) for the *next* iteration is applied to every environment,
   keeping PPO's state, normalisers and optimizer (MHIT, Sec. IV-A);
2. one `metrics.jsonl` line with exactly this iteration's statistics, and `status.json` (both written by the
   run's `training.recorder.Recorder`, which also draws the progress bar);
3. a checkpoint every `checkpoint_every` iterations, at the end, and on SIGTERM/SIGINT (then status
   `cancelled` and exit code 143/130);
4. at the end, the evaluation of the deterministic policy into `eval.json` (and, when enabled, the
   disturbance grid of Sec. V-B).

The environment of a run is built in one place (`Trainer._setup`), innermost first: the method's MotionEnv
(`build_env`), IT's DeepMimic wrapper (`training.imitation`: RSI, ET, the imitation reward) for a method with
`imitation`, then the concurrent estimator's history group (`training.estimator.wrap_env`, Sec. IV-C) for a
method with `estimator`, whose actor (`EstimatorActor`) and PPO subclass (`EstimatorPPO`) enter through
rsl-rl-lib's `class_name` hooks. Evaluation, export and the viewer rebuild the same observations from the
checkpoint's recorded actor (`checkpoints.load_actor` + `checkpoints.bind_policy`).
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import torch

from mhit_core.errors import InputError
from mhit_core.state import StateError
from mhit_core.training import adaptive, legacy
from mhit_core.training.build import (
    TrainingError,
    _jsonable,
    apply_lambda,
    build_env,
    env_settings,
    final_evaluation_seed,
    resolve_threads,
    rsl_train_cfg,
)
from mhit_core.training.checkpoints import (
    ENV_STATE_FORMAT,
    FORMAT,
    RunDir,
    load_checkpoint,
    rng_state,
    seed_everything,
    set_rng_state,
)
from mhit_core.training.config import TrainConfig
from mhit_core.training.matmul import use_onednn
from mhit_core.training.methods import get_method
from mhit_core.training.recorder import Recorder
from mhit_core.training.schedule import LambdaSchedule, dt_for_lambda
from mhit_core.training.starting_points import start_mismatch
from mhit_core.training.vecenv import MotionVecEnv

EXIT_CANCELLED = {signal.SIGTERM: 143, signal.SIGINT: 130}


class Trainer:
    """One run: `Trainer(cfg, out).run()` -> exit code (0, 143 cancelled by SIGTERM, 130 by SIGINT)."""

    def __init__(
        self,
        cfg: TrainConfig,
        out: str | Path,
        *,
        resume: bool = False,
        progress: bool = True,
        evaluate: bool = True,
    ) -> None:
        self.cfg = cfg
        self.run_dir = RunDir(out)
        self.resume = resume
        self.progress = progress
        self.evaluate_at_end = evaluate
        self.spec = get_method(cfg.method)
        self.schedule = LambdaSchedule(cfg.schedule)
        self._signal: int | None = None
        self._started = False
        self.start_iteration = 0
        self.lam: float | None = None
        self.dt: float | None = None  # the physics step of the current lambda (the SRB's fixed one)
        self.sim2real_scale: float | None = None  # `set_sim2real_scale_for`: None until a ramp sets one
        # schedule.kind = adaptive (MHIT): the step control's state and the snapshot of its last good lambda
        self.adaptive: adaptive.AdaptiveState | None = None
        self.adaptive_snapshot: dict[str, Any] | None = None
        if self.spec.lam == "schedule" and cfg.schedule.kind == "adaptive":
            self.adaptive = adaptive.start(cfg.schedule.lam_start, cfg.schedule.adaptive)

    # ------------------------------------------------------------------ set-up
    def _setup(self) -> None:
        cfg = self.cfg
        self.update_threads = resolve_threads(cfg.threads)
        self.rollout_threads = min(self.update_threads, cfg.rollout_threads or self.update_threads)
        torch.set_num_threads(self.update_threads)
        self.onednn_matmul = use_onednn(cfg.onednn_matmul)
        seed_everything(cfg.seed)
        self.use_estimator = self._uses_estimator()
        if self.resume and self.spec.backend == "fullbody":
            legacy.pin_recorded_backend(cfg)
        motion_env = build_env(cfg, self.spec, training=True)
        self.reference = self._imitation_reference() if self.spec.imitation else None
        self.env, self.venv = self._wrap_env(motion_env)
        self.num_steps = max(1, round(cfg.rollout_s / self.venv.control_dt))
        self.train_cfg = rsl_train_cfg(cfg, self.spec, self.num_steps)
        if self.use_estimator:
            from mhit_core.training import estimator as est

            self.train_cfg = est.estimator_train_cfg(self.train_cfg, cfg.estimator)
        from mhit_core.training.vecenv import return_upper_bound

        self.return_bound = return_upper_bound(self.env, self.venv.max_episode_length)
        from rsl_rl.runners import OnPolicyRunner

        # rsl-rl prints the models on construction; keep stdout for what the user asked for.
        with contextlib.redirect_stdout(io.StringIO()):
            self.runner = OnPolicyRunner(self.venv, self.train_cfg, log_dir=None, device=cfg.device)
        self.alg = self.runner.alg
        obs = self.venv.get_observations()
        self.obs_dims = {k: int(obs[k].shape[-1]) for k in obs.keys()}  # noqa: SIM118 - a TensorDict iterates its batch
        self._recorded = dict(
            cfg.resolved or {}
        )  # what config.json said before this start (a resume's history)
        cfg.resolved = {
            "num_steps_per_env": self.num_steps,
            "control_dt": self.venv.control_dt,
            "max_episode_length": self.venv.max_episode_length,
            "samples_per_iteration": self.num_steps * self.venv.num_envs,
            "obs_dims": self.obs_dims,
            "num_actions": self.venv.num_actions,
            "threads": self.update_threads,
            "rollout_threads": self.rollout_threads,
            "onednn_matmul": self.onednn_matmul,
            "backend": self.spec.backend,
            "estimator": self.use_estimator,
            "return_upper_bound": self.return_bound,
            "env": env_settings(self.env),
            "rsl_rl": _jsonable(self.train_cfg),
        }
        if self.reference is not None:
            cfg.resolved["imitation_reference"] = {"file": "reference.npz", **self.reference.summary()}
        self.recorder = Recorder(
            self.run_dir,
            cfg,
            alg=self.alg,
            samples=self.num_steps * self.venv.num_envs,
            return_bound=self.return_bound,
            estimator=self.use_estimator,
            progress=self.progress,
        )

    def _wrap_env(self, env: Any) -> tuple[Any, MotionVecEnv]:
        """The training env around the method's MotionEnv `env`, innermost first: IT's DeepMimic wrapper (RSI,
        ET, the imitation reward), the estimator's history group; and rsl-rl's view of it."""
        cfg = self.cfg
        if self.reference is not None:  # IT: the DeepMimic env around the motion env (innermost wrapper)
            from mhit_core.training.imitation import make_imitation_env

            env = make_imitation_env(env, self.reference, cfg.imitation)
        if self.use_estimator:  # the proprio-history group the estimator reads (Sec. IV-C)
            from mhit_core.training import estimator as est

            env = est.wrap_env(env, cfg.estimator)
        return env, MotionVecEnv(env, cfg={"motion": cfg.motion, "method": cfg.method})

    def _stamp_provenance(self) -> None:
        """`resolved.provenance`: the commit and stack the run started on; `resolved.resumed_on`: one entry per
        resume, appended (`training.provenance`). A run recorded before provenance existed says so."""
        from mhit_core.training.provenance import provenance

        now = provenance(self.start_iteration)
        if not self.resume:
            self.cfg.resolved["provenance"] = now
            return
        before = self._recorded
        self.cfg.resolved["provenance"] = before.get("provenance") or {"commit": "unrecorded", "iteration": 0}
        self.cfg.resolved["resumed_on"] = [*(before.get("resumed_on") or []), now]

    def _uses_estimator(self) -> bool:
        """The method's estimator, unless `estimator.enabled` is off; a resumed run keeps the actor it was built
        with (a full-body run recorded before the estimator existed continues with its plain MLP actor)."""
        if not (self.spec.estimator and self.cfg.estimator.enabled):
            return False
        if self.resume:
            recorded = ((self.cfg.resolved.get("rsl_rl") or {}).get("actor") or {}).get("class_name")
            if recorded is not None and "EstimatorActor" not in str(recorded):
                self.cfg.estimator.enabled = False  # config.json then says what the run trains with
                return False
        return True

    def _imitation_reference(self) -> Any:
        """IT's reference: the run's own `reference.npz` (resume), else recorded from the --from SRB policy."""
        from mhit_core.training import imitation as im

        path = self.run_dir.root / "reference.npz"
        if self.resume and path.is_file():
            return im.ImitationReference.load(path, device=self.cfg.device)
        src = self.cfg.init_checkpoint
        if not src:
            raise TrainingError("method it records its reference from an SRB checkpoint: --from CHECKPOINT")
        saved = rng_state()  # the recording must not shift the run's random stream
        try:
            ref = im.record_from_checkpoint(
                src, None, motion=self.cfg.motion, episodes=self.cfg.imitation.reference_episodes,
                seed=self.cfg.seed, feasibility=self.cfg.imitation.feasibility,
            )  # fmt: skip
        except (ValueError, KeyError, FileNotFoundError) as exc:
            raise TrainingError(f"--from {src}: cannot record the imitation reference ({exc})") from None
        finally:
            set_rng_state(saved)
        return ref

    def _check_start(self, path: str) -> None:
        """`--from` must fit the run's method and motion (`starting_points.start_mismatch`)."""
        try:
            src = load_checkpoint(path, map_location="cpu")["config"]
            src_method, src_motion = str(src["method"]), str(src["motion"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise TrainingError(f"--from {path}: not a usable checkpoint ({exc})") from None
        problem = start_mismatch(
            self.cfg.method, self.cfg.motion, src_method, src_motion, full_body_sources=True
        )
        if problem:
            raise TrainingError(f"--from {path}: {problem}")

    def _init_from(self, path: str) -> None:
        """`--from`: start from another run's policy (weights and normalisers; fresh optimizer, iteration 0).

        An SRB actor loads into the estimator actor's policy network (its estimator starts fresh). IT only
        records its reference from the checkpoint: its policy starts random (`MethodSpec.init_policy`)."""
        if not (self.spec.init_policy or self.spec.load_critic):
            return
        ckpt = load_checkpoint(path, map_location=self.cfg.device)
        try:
            if self.spec.init_policy:
                self.alg.get_policy().load_state_dict(ckpt["actor_state_dict"])
            if self.spec.load_critic and "critic_state_dict" in ckpt:
                self.alg.critic.load_state_dict(ckpt["critic_state_dict"])
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[-1].strip()[:200]
            raise TrainingError(
                f"--from {path}: its networks do not fit this run's policy.* sizes ({first})"
            ) from None

    def _restore(self) -> None:
        """`--resume`: state of the last checkpoint; metrics lines past it are dropped (they will be rerun)."""
        if not self.run_dir.latest.is_file():
            self.start_iteration = 0
            self.run_dir.truncate_metrics(0)
            return
        ckpt = load_checkpoint(self.run_dir.latest, map_location=self.cfg.device)
        if int(ckpt["next_iteration"]) > self.cfg.iterations:
            raise TrainingError(
                f"the run already has {ckpt['next_iteration']} iterations; --iterations must be at least that"
            )
        self.alg.load(ckpt, None, strict=True)
        self.start_iteration = int(ckpt["next_iteration"])
        if self.adaptive is not None and ckpt.get("adaptive"):
            self.adaptive = adaptive.AdaptiveState.from_dict(ckpt["adaptive"]["state"])
            self.adaptive_snapshot = ckpt["adaptive"]["snapshot"]
        self._restore_env(ckpt.get("env_state"))
        if "rng" in ckpt:  # after the env: a rebuilt env must not shift the run's random streams
            set_rng_state(ckpt["rng"])
        self.run_dir.truncate_metrics(self.start_iteration)

    def env_state(self) -> dict[str, Any]:
        """What continues the very episodes the run is in (latest.pt's `env_state`; docs/training.md,
        "Run directory, checkpoints, cancellation, resume"): every layer of the env (`state.Stateful`: the backend's physics state and per-copy arrays, the
        MotionEnv's episode buffers and generator, the wrappers' history and RSI generator), the vecenv's
        running returns, and the trainer's own carry between iterations (the lambda and sim-to-real scale the
        env is at; the physics step follows from the lambda)."""
        return {
            "format": ENV_STATE_FORMAT,
            "env": self.env.state_dict(),
            "vecenv": self.venv.state_dict(),
            "trainer": {"lam": self.lam, "sim2real_scale": self.sim2real_scale},
        }

    def _restore_env(self, state: Any) -> None:
        """`--resume`: the env at the checkpoint's iteration end, so the run continues bit for bit. A checkpoint
        without it (recorded before it was saved), or with one this version cannot load, resumes with fresh
        episodes in every environment, as before: one line on stderr says so."""
        if not (isinstance(state, dict) and state.get("format") == ENV_STATE_FORMAT):
            print(
                f"resume: {self.run_dir.latest} holds no environment state (recorded before it was saved); "
                "every environment starts a new episode",
                file=sys.stderr,
            )
            return
        try:
            self.env.load_state_dict(state["env"])
            self.venv.load_state_dict(state["vecenv"])
            carry = state["trainer"]
        except (StateError, KeyError, TypeError) as exc:
            print(
                f"resume: the environment state in {self.run_dir.latest} does not fit this version's "
                f"({str(exc).splitlines()[0][:200]}); every environment starts a new episode",
                file=sys.stderr,
            )
            # a partly loaded env is no state to continue from: a new one, as a resume without a state has
            self.env, self.venv = self._wrap_env(build_env(self.cfg, self.spec, training=True))
            return
        if carry.get("lam") is not None:  # (the SRB's methods have none; their step is found as before)
            self._lambda_applied(float(carry["lam"]))
        scale = carry.get("sim2real_scale")
        self.sim2real_scale = None if scale is None else float(scale)

    def checkpoint_state(self, next_iteration: int) -> dict[str, Any]:
        """A checkpoint's content without the env state (every `model_*.pt`; `_save` adds the env's to
        latest.pt, the file a resume reads)."""
        state = self.alg.save()
        state.update(
            {
                "format": FORMAT,
                "iter": next_iteration - 1,  # rsl-rl-lib's meaning: the last completed iteration
                "next_iteration": next_iteration,
                "learning_rate": self.alg.learning_rate,
                "lam": self.lam,
                "schedule_index": self.schedule.index(next_iteration)
                if self.spec.lam == "schedule" and self.adaptive is None
                else None,
                "adaptive": None
                if self.adaptive is None
                else {"state": self.adaptive.to_dict(), "snapshot": self.adaptive_snapshot},
                "config": self.cfg.to_dict(),
                "obs_dims": self.obs_dims,
                "num_actions": self.venv.num_actions,
                "rng": rng_state(),
                "infos": {"motion": self.cfg.motion, "method": self.cfg.method, "time": time.time()},
            }
        )
        return state

    def _save(self, next_iteration: int) -> Path:
        return self.run_dir.save_checkpoint(
            self.checkpoint_state(next_iteration), next_iteration - 1, env_state=self.env_state()
        )

    def set_privileged_for(self, iteration: int | None) -> None:
        """The estimator actor's input for this iteration: the true values during `estimator.warmup_iterations`
        (and always with `estimator.privileged`), else the estimate. None: the recorded setting (evaluation)."""
        if not self.use_estimator:
            return
        c = self.cfg.estimator
        warm = iteration is not None and iteration < c.warmup_iterations
        self.alg.get_policy().estimator_cfg.privileged = bool(c.privileged or warm)

    # ------------------------------------------------------------------ signals
    def _on_signal(self, signum: int, _frame: Any) -> None:
        self._signal = signum

    @contextlib.contextmanager
    def _signals(self):
        old = {s: signal.signal(s, self._on_signal) for s in EXIT_CANCELLED}
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    # ------------------------------------------------------------------ one iteration
    def set_lambda_for(self, iteration: int) -> None:
        if self.spec.lam == "none":
            lam = None
        elif self.spec.lam == "schedule":
            lam = self.schedule.lam(iteration) if self.adaptive is None else self.adaptive.lam
        else:
            lam = self.cfg.schedule.lam_end
        if lam is None:
            if self.dt is None:  # the SRB: its fixed physics step
                backend = getattr(self.env, "backend", None)
                dt = getattr(backend, "dt", None)
                sub = getattr(getattr(backend, "cfg", None), "substeps", None)
                if dt is None and sub:
                    dt = self.venv.control_dt / float(sub)
                self.dt = float(dt) if dt is not None else None
            return
        if lam != self.lam:
            apply_lambda(self.env, lam)
            self._lambda_applied(lam)

    def _lambda_applied(self, lam: float) -> None:
        """The trainer's lambda and physics step after the env was set to `lam` (by `apply_lambda`, or by a
        resume's env state, whose backend rebuilt the step from its own config)."""
        self.lam = lam
        dt = getattr(getattr(self.env, "backend", None), "dt", None)  # what the backend now uses
        self.dt = float(dt) if dt is not None else dt_for_lambda(lam, self.cfg.env.get("timestep"))

    def set_sim2real_scale_for(self, iteration: int) -> None:
        """The deployment profile's ramp-in (`TrainConfig.sim2real_ramp`): the full-body env's sim-to-real options
        at this iteration's scale. A run without a ramp never calls the backend (its options stay as built)."""
        ramp = self.cfg.sim2real_ramp
        if ramp.iterations == 0 or self.spec.backend != "fullbody":
            return
        path_end = self.schedule.path_end if self.spec.lam == "schedule" and self.adaptive is None else 0
        scale = ramp.scale(iteration, path_end)
        if scale != self.sim2real_scale:
            self.env.set_sim2real_scale(scale)
            self.sim2real_scale = scale

    def adapt(self, metrics: dict[str, float]) -> None:
        """schedule.kind = adaptive: the step control after an iteration (`training.adaptive.observe`). An
        advance or a stall snapshots the policy and optimizer that caught up (the retreat target), a retreat
        restores them; the iteration's metrics record the decision (`schedule/*`)."""
        state = self.adaptive
        if state is None:
            return
        cfg = self.cfg.schedule
        new, decision = adaptive.observe(state, metrics.get(cfg.adaptive.signal), cfg.adaptive, cfg.lam_end)
        if decision in ("advance", "stall"):
            self.adaptive_snapshot = copy.deepcopy(self.alg.save())
        elif decision == "retreat" and self.adaptive_snapshot is not None:
            self.alg.load(copy.deepcopy(self.adaptive_snapshot), None, strict=True)
        self.adaptive = new
        metrics["schedule/step"] = float(new.step)
        metrics["schedule/next_lam"] = float(new.lam)
        metrics["schedule/retreat"] = 1.0 if decision == "retreat" else 0.0
        metrics["schedule/retreats"] = float(new.retreats)
        metrics["schedule/advances"] = float(new.advances)

    def iteration(self, it: int) -> dict[str, float]:
        alg, venv = self.alg, self.venv
        self.set_lambda_for(it)
        self.set_sim2real_scale_for(it)
        self.set_privileged_for(it)
        t0 = time.perf_counter()
        physics0 = self._physics_s()
        obs = venv.get_observations()
        torch.set_num_threads(self.rollout_threads)
        with torch.inference_mode():
            for _ in range(self.num_steps):
                actions = alg.act(obs)
                obs, rewards, dones, extras = venv.step(actions)
                alg.process_env_step(obs, rewards, dones, extras)
            alg.compute_returns(obs)
        t1 = time.perf_counter()
        torch.set_num_threads(self.update_threads)
        losses = alg.update()
        t2 = time.perf_counter()
        m = self.recorder.metrics(
            venv.pop_stats(),
            losses,
            t1 - t0,
            t2 - t1,
            lam=self.lam,
            sim2real_scale=self.sim2real_scale,
            dt=self.dt,
        )
        physics1 = self._physics_s()
        if physics1 is not None and physics0 is not None:
            m["perf/physics_s"] = physics1 - physics0
        return m

    def _physics_s(self) -> float | None:
        """The backend's cumulative physics wall time (full body), None for a backend that does not keep one."""
        value = getattr(getattr(self.env, "backend", None), "physics_s", None)
        return float(value) if value is not None else None

    # ------------------------------------------------------------------ the run
    def run(self) -> int:
        rd, cfg = self.run_dir, self.cfg
        it = 0
        with self._signals():
            if not self.resume and cfg.init_checkpoint:
                self._check_start(cfg.init_checkpoint)  # before IT records a reference from it
            # A config the environment rejects (an unknown env.* key) fails here, before anything is written.
            self._setup()
            if not self.resume and cfg.init_checkpoint:
                self._init_from(
                    cfg.init_checkpoint
                )  # a source that does not fit fails before anything is written
            rd.create()
            try:
                ref_path = rd.root / "reference.npz"
                if self.reference is not None and not ref_path.is_file():
                    self.reference.save(ref_path)
                if self.resume:
                    self._restore()
                it = self.start_iteration
                self._stamp_provenance()
                cfg.save(rd.config)
                self.recorder.status("running", it, "resumed" if self.resume else "starting")
                self._started = True
                code = self._loop()
                if code:
                    return code
                it = cfg.iterations
                if self.evaluate_at_end:
                    self.recorder.status("running", it, "evaluating")
                    rd.write_eval(self.final_evaluation(it))
                self.recorder.status("succeeded", it, "done")
                return 0
            except BaseException as exc:
                if isinstance(exc, TrainingError | InputError) and not self._started:
                    raise  # the run could not start (bad --resume/--from, a refused checkpoint): record unchanged
                self.recorder.failed(exc, it)
                if not isinstance(exc, TrainingError | InputError | KeyboardInterrupt):
                    traceback.print_exc(file=sys.stderr)
                raise

    def final_evaluation(self, iteration: int) -> dict[str, Any]:
        """eval.json: the deterministic policy on `eval_episodes` fresh episodes of the plain motion env (IT
        too: no RSI), observations built as in training; plus the disturbance grid when enabled."""
        from mhit_core.evaluation.evaluate import evaluate_policy

        cfg = self.cfg
        seed = final_evaluation_seed(cfg)
        self.set_privileged_for(None)
        actor = self.alg.get_policy()
        threads = torch.get_num_threads()
        torch.set_num_threads(self.rollout_threads)
        try:
            result = evaluate_policy(actor, cfg, episodes=cfg.eval_episodes, seed=seed)
            result["iteration"] = iteration
            if cfg.disturbance.enabled:
                from mhit_core.evaluation.disturbance import disturbance_grid_for

                result["disturbances"] = disturbance_grid_for(actor, cfg, seed=seed)
            if cfg.robustness.active(cfg.env, self.spec.backend):
                result["robustness"] = self._robustness_report(actor, seed)
        finally:
            torch.set_num_threads(threads)
        return result

    def _robustness_report(self, actor: Any, seed: int) -> dict[str, Any]:
        """The final evaluation's robustness report (`TrainConfig.robustness`), drawn as robustness.png."""
        from mhit_core.evaluation import robustness as rb

        r = self.cfg.robustness
        rcfg = rb.RobustnessConfig(
            profile=r.profile_for(self.cfg.env),
            scales=tuple(r.scales),
            episodes=r.episodes or self.cfg.eval_episodes,
            seed=seed,
        )
        report = rb.evaluate_robustness(actor, self.cfg, rcfg)
        rb.plot_report(report, self.run_dir.root / "robustness.png")
        return report

    def periodic_evaluation(self, iteration: int) -> dict[str, float]:
        """`eval/*` metrics of the policy after `iteration` iterations: the final evaluation's protocol on
        `eval_episodes` episodes (its own seed per evaluation; the training RNG streams are left as they were, so
        a resumed run continues identically)."""
        from mhit_core.evaluation.evaluate import evaluate_policy

        t0 = time.perf_counter()
        self.set_privileged_for(None)
        threads = torch.get_num_threads()
        try:
            res = evaluate_policy(
                self.alg.get_policy(),
                self.cfg,
                episodes=self.cfg.eval_episodes,
                seed=self.cfg.seed + iteration,
            )
        finally:
            torch.set_num_threads(threads)
        out = {
            f"eval/{k}": float(v)
            for k, v in res.items()
            if isinstance(v, int | float)
            and not isinstance(v, bool)
            and k not in ("seed", "episodes")
            and not k.endswith("_std")
        }
        out["perf/eval_s"] = time.perf_counter() - t0
        return {k: v for k, v in out.items() if math.isfinite(v)}

    def _loop(self) -> int:
        cfg, rec = self.cfg, self.recorder
        with rec.iterations(self.start_iteration):
            self.alg.train_mode()
            last_saved = self.start_iteration
            for it in range(self.start_iteration, cfg.iterations):
                metrics = self.iteration(it)
                self.adapt(metrics)
                if cfg.eval_every and (it + 1) % cfg.eval_every == 0:
                    metrics.update(self.periodic_evaluation(it + 1))
                rec.append(it, metrics)
                done = it + 1
                if done % cfg.checkpoint_every == 0 or done == cfg.iterations or self._signal is not None:
                    self._save(done)
                    last_saved = done
                if self._signal is not None:
                    rec.status("cancelled", done, f"stopped by signal {self._signal}")
                    return EXIT_CANCELLED.get(self._signal, 143)
                rec.status("running", done, "")
                rec.advance(metrics)
            if self.start_iteration >= cfg.iterations and last_saved < cfg.iterations:
                self._save(cfg.iterations)
        return 0
