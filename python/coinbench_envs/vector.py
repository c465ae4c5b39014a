"""A vector of task envs stepping in lockstep, one spawned worker process each.

Threads are ruled out (the GIL, and one GL context per thread that renders), and
so is fork (a child forked after a GL context exists hangs), so workers are
*spawned*, with the venv's interpreter set explicitly: inside an embedded
interpreter `sys.executable` is not the venv's python.

Frames travel through one shared-memory block of N×H×W×3 bytes: worker i renders
straight into slot i, and the parent hands the whole block to Rust as one numpy
array that is never reallocated. Everything else (proprio, state, reward, done,
success) is small and goes through the worker's pipe.

`workers=0` runs the envs in this process, in the same buffer, for N=1 runs and
for the sequential baseline.
"""

import multiprocessing as mp
import os
import time
import traceback
from multiprocessing import connection, shared_memory

import numpy as np

from .common import frame_size, make
from .egl_devices import egl_cuda_devices, egl_device_for


class WorkerCrashed(RuntimeError):
    """A worker process died without answering (segfault, OOM kill, os._exit)."""


class SimulatorError(RuntimeError):
    """An exception inside a worker's simulator; the message carries its traceback."""


def _die_with_parent():
    """Linux: have the kernel kill this worker when its parent dies, however it dies
    (a Ctrl-C'd or killed harness never finalises its embedded interpreter, so
    multiprocessing's own clean-up of daemon children does not run)."""
    try:
        import ctypes
        import signal

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL))
    except (OSError, AttributeError):
        pass


def _recv_soon(conn, spin_s=0.001):
    """`conn.recv()`, polling for up to `spin_s` first (yielding the core to anything
    runnable). A worker that blocks on the pipe between lockstep steps pays the wake-up
    of an idle core on every step: on these 2-core VMs, 2 DMC workers gave 250 env
    steps/s blocking and 380-420 polling (`bench sim`). Only workers poll: the parent
    polling too took the cores the workers render on (310)."""
    deadline = time.perf_counter() + spin_s
    while not conn.poll(0):
        if time.perf_counter() > deadline:
            break
        os.sched_yield()
    return conn.recv()


def _egl_device_of(index):
    """The EGL device worker `index` renders on: one of the run's GPUs (those
    CUDA_VISIBLE_DEVICES shows) per worker in turn, matched to EGL's list by the CUDA
    number each EGL device reports (egl_devices.py), unless the user chose one with
    MUJOCO_EGL_DEVICE_ID or another MUJOCO_GL. None leaves MuJoCo's choice (the first
    device; llvmpipe where there is no GPU)."""
    if os.environ.get("MUJOCO_GL", "egl") != "egl" or "MUJOCO_EGL_DEVICE_ID" in os.environ:
        return None
    return egl_device_for(index, os.environ.get("CUDA_VISIBLE_DEVICES"), egl_cuda_devices())


def _start_with_egl_device(proc, egl_device):
    """Starts `proc` with MUJOCO_EGL_DEVICE_ID set to `egl_device` in its environment:
    a spawned process copies the parent's environment when it starts, and MuJoCo reads
    the variable when it is imported, before any of the worker's code could set it."""
    if egl_device is None:
        proc.start()
        return
    os.environ["MUJOCO_EGL_DEVICE_ID"] = egl_device
    try:
        proc.start()
    finally:
        del os.environ["MUJOCO_EGL_DEVICE_ID"]


def _copy_frame(slot, obs):
    """The observation's frame into its shared-memory slot; none while rendering is off."""
    if obs["pixels"] is not None:
        np.copyto(slot, obs["pixels"])


def _worker_main(index, spec, render, shm_name, conn, render_threads):
    _die_with_parent()
    # Mesa's CPU rasteriser (llvmpipe) starts one thread per core in every process;
    # N workers share the cores instead of each claiming all of them. The user's own
    # setting wins, and GPU drivers ignore it.
    os.environ.setdefault("LP_NUM_THREADS", str(render_threads))
    shm = shared_memory.SharedMemory(name=shm_name)
    env = frames = slot = None
    try:
        env = make(spec, render)
        height, width = frame_size(render)
        frames = np.ndarray((index + 1, height, width, 3), dtype=np.uint8, buffer=shm.buf)
        slot = frames[index]
        conn.send(("ready", env.proprio_dim, env.action_dim))
        fault = None  # a test hook's fault for the next step
        while True:
            command, payload = _recv_soon(conn)
            try:
                if command == "step" and fault == "raise_on_step":
                    fault = None
                    raise RuntimeError("injected fault: the simulator raised on this step")
                if command == "step" and fault == "hang_on_step":
                    time.sleep(3600)
                if command == "reset":
                    obs = env.reset(payload)
                    _copy_frame(slot, obs)
                    conn.send(("ok", obs["proprio"], obs["state"], 0.0, False, False))
                elif command == "step":
                    obs, reward, done, info = env.step(payload)
                    _copy_frame(slot, obs)
                    conn.send(("ok", obs["proprio"], obs["state"], reward, done, info["success"]))
                elif command == "rendering":
                    env.rendering = bool(payload)
                    conn.send(("ok",))
                elif command == "physics_state":
                    conn.send(("ok", env.physics_state()))
                elif command == "crash":
                    # Test hook: die the way a segfaulting simulator does, without a word.
                    os._exit(11)
                elif command == "fault":
                    # Test hook: the next step raises, or never answers, as a broken simulator's.
                    fault = payload
                    conn.send(("ok",))
                elif command == "close":
                    conn.send(("ok",))
                    return
                else:
                    conn.send(("error", f"unknown command {command!r}"))
            except Exception:
                conn.send(("error", traceback.format_exc()))
    except Exception:
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:
            pass
    finally:
        if env is not None:
            env.close()
        slot = frames = None
        shm.close()


class VectorEnv:
    """N envs of one task, reset with one seed each and stepped together."""

    def __init__(self, spec, render, num_envs, workers, python=None, start_timeout=300.0):
        self.num_envs = int(num_envs)
        height, width = frame_size(render)
        self.frame_shape = (height, width, 3)
        self.proprio = None
        self.state = [None] * self.num_envs
        self.rewards = np.zeros(self.num_envs, dtype=np.float64)
        self.dones = np.zeros(self.num_envs, dtype=bool)
        self.successes = np.zeros(self.num_envs, dtype=bool)
        self._procs, self._conns, self._envs = [], [], []
        self._shm = None
        self._pending = None
        # Seconds a worker may take to answer a reset or step before it is called hung;
        # None waits forever. Set from Rust (`VecEnv::new`: COINBENCH_WORKER_TIMEOUT_S).
        self.step_timeout = None
        self._seeds = [None] * self.num_envs
        self._steps = [0] * self.num_envs
        if workers:
            if workers != self.num_envs:
                raise ValueError(f"one worker per env: got {workers} workers for {self.num_envs} envs")
            size = self.num_envs * height * width * 3
            self._shm = shared_memory.SharedMemory(create=True, size=size)
            self.frames = np.ndarray((self.num_envs, height, width, 3), dtype=np.uint8, buffer=self._shm.buf)
            ctx = mp.get_context("spawn")
            render_threads = max(1, (os.cpu_count() or 1) // self.num_envs)
            if python:
                ctx.set_executable(python)
            try:
                for i in range(self.num_envs):
                    parent, child = ctx.Pipe()
                    proc = ctx.Process(
                        target=_worker_main,
                        args=(i, spec, render, self._shm.name, child, render_threads),
                        daemon=True,
                        name=f"coinbench-worker-{i}",
                    )
                    _start_with_egl_device(proc, _egl_device_of(i))
                    child.close()
                    self._procs.append(proc)
                    self._conns.append(parent)
                for i in range(self.num_envs):
                    reply = self._recv(i, timeout=start_timeout)
                    self.proprio_dim, self.action_dim = reply[1], reply[2]
            except BaseException:
                self.close()
                raise
        else:
            self.frames = np.zeros((self.num_envs, height, width, 3), dtype=np.uint8)
            self._envs = [make(spec, render) for _ in range(self.num_envs)]
            self.proprio_dim, self.action_dim = self._envs[0].proprio_dim, self._envs[0].action_dim
        self.proprio = np.zeros((self.num_envs, self.proprio_dim), dtype=np.float32)

    # -- worker plumbing -------------------------------------------------------------
    def _last_command(self, i):
        if self._seeds[i] is None:
            return "its start"
        if self._steps[i] == 0:
            return f"reset with seed {self._seeds[i]}"
        return f"step {self._steps[i]} of the episode from seed {self._seeds[i]}"

    def _recv(self, i, timeout=None):
        conn, proc = self._conns[i], self._procs[i]
        ready = connection.wait([conn, proc.sentinel], timeout=timeout)
        if not ready:
            pid, last = proc.pid, self._last_command(i)
            self.close()
            raise WorkerCrashed(
                f"worker {i} (pid {pid}) did not answer within {timeout:g} s to {last}; the workers were shut "
                "down (COINBENCH_WORKER_TIMEOUT_S sets how long a worker may take)"
            )
        if conn in ready:
            try:
                reply = conn.recv()
            except (EOFError, OSError):
                reply = None  # the worker died mid-message
            if reply is not None:
                if reply[0] == "error":
                    raise SimulatorError(f"worker {i} raised:\n{reply[1]}")
                return reply
        proc.join(timeout=1.0)
        code = proc.exitcode
        self.close()
        raise WorkerCrashed(f"worker {i} (pid {proc.pid}) died with exit code {code}; the other workers were shut down")

    def _gather(self, indices):
        """Every reply of the workers in `indices`, all read even when one of them reports
        an error, so that the next command reads its own replies; then the first error."""
        failure = None
        for i in indices:
            try:
                self._store(i, self._recv(i, timeout=self.step_timeout))
            except SimulatorError as e:
                failure = failure or e
        if failure is not None:
            raise failure

    def _store(self, i, reply):
        _, proprio, state, reward, done, success = reply
        self.proprio[i] = proprio
        self.state[i] = state
        self.rewards[i] = reward
        self.dones[i] = done
        self.successes[i] = success

    # -- the interface used from Rust ---------------------------------------------
    def reset(self, seeds):
        """Resets env i with seeds[i]; a seed of None leaves env i as it is."""
        seeds = list(seeds)
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset needs {self.num_envs} seeds, got {len(seeds)}")
        if self._envs:
            for i, (env, seed) in enumerate(zip(self._envs, seeds)):
                if seed is None:
                    continue
                obs = env.reset(seed)
                _copy_frame(self.frames[i], obs)
                self._store(i, ("ok", obs["proprio"], obs["state"], 0.0, False, False))
            return
        for i, seed in enumerate(seeds):
            if seed is not None:
                self._seeds[i], self._steps[i] = int(seed), 0
                self._conns[i].send(("reset", int(seed)))
        self._gather([i for i, seed in enumerate(seeds) if seed is not None])

    def step_async(self, actions, active=None):
        """Sends actions[i] to env i (for the envs in `active`, all by default)."""
        actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        active = list(range(self.num_envs)) if active is None else list(active)
        if self._envs:
            self._pending = (actions, active)
            return
        for i in active:
            self._steps[i] += 1
            self._conns[i].send(("step", actions[i]))
        self._pending = (None, active)

    def step_wait(self):
        actions, active = self._pending
        self._pending = None
        if self._envs:
            for i in active:
                obs, reward, done, info = self._envs[i].step(actions[i])
                _copy_frame(self.frames[i], obs)
                self._store(i, ("ok", obs["proprio"], obs["state"], reward, done, info["success"]))
            return
        self._gather(active)

    def step(self, actions, active=None):
        self.step_async(actions, active)
        self.step_wait()

    def set_rendering(self, on):
        """Frames on (the default) or off for every env: off, the frames in shared
        memory stay as they were, and a step costs only the physics."""
        if self._envs:
            for env in self._envs:
                env.rendering = bool(on)
            return
        for conn in self._conns:
            conn.send(("rendering", bool(on)))
        for i in range(self.num_envs):
            self._recv(i)

    def physics_state(self, i):
        if self._envs:
            return self._envs[i].physics_state()
        self._conns[i].send(("physics_state", None))
        return self._recv(i)[1]

    def inject_fault(self, i, fault):
        """Test hook: worker i dies abruptly now (`crash`), or its next step raises
        (`raise_on_step`) or never answers (`hang_on_step`)."""
        if fault == "crash":
            self._conns[i].send(("crash", None))
        else:
            self._conns[i].send(("fault", fault))
            self._recv(i)

    def worker_pids(self):
        return [p.pid for p in self._procs]

    def close(self):
        for conn, proc in zip(self._conns, self._procs):
            if proc.is_alive():
                try:
                    conn.send(("close", None))
                except (BrokenPipeError, OSError):
                    pass
        for proc in self._procs:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=2.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
        for conn in self._conns:
            conn.close()
        self._procs, self._conns = [], []
        for env in self._envs:
            env.close()
        self._envs = []
        if self._shm is not None:
            self.frames = np.zeros((0,) + self.frame_shape, dtype=np.uint8)
            # Unlink first: closing fails while Rust still holds a view of the block,
            # and the block must not outlive the vector in /dev/shm either way.
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
            try:
                self._shm.close()
            except BufferError:
                pass
            self._shm = None
