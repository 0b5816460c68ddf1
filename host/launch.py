"""Launch strategies: how one frame's kernels are enqueued on a device.

The variant (``ndrange`` or ``pipeline``) and the device's build target
(:func:`lscem.runtime.platform_target`) pick one of three (:func:`strategy_for`):

================== ========= ===================== =========================================
strategy           variant   target                what runs
================== ========= ===================== =========================================
ndrange            ndrange   any                   ``raycast``: one work-item per ray packet
emulated-pipeline  pipeline  emulation (PoCL, ...) ``ray_setup``, ``sample_fetch``,
                                                   ``composite``, ``write_out`` one after
                                                   another per tile of packets, NUM_CU
                                                   work-items each; channels are buffers
                                                   whose element counts the host checks
device-pipeline    pipeline  INTEL_FPGA            every replica ``<stage>_<c>`` enqueued
                                                   once per frame (or accumulation update)
                                                   as a task over the whole image, each on
                                                   a command queue of its own; the channels
                                                   are the device's FIFOs
================== ========= ===================== =========================================

The device pipeline is what Intel's FPGA emulator (``lscem[intel]``) and a board run.
Its stages block on their channels, so they must all be in flight at once: one queue
per task (an in-order queue holding two stages would deadlock as soon as the first
filled its channel).  A stage that never finishes (a producer and a consumer that
disagree on how many elements pass, a device that hangs) is turned by a watchdog into
:class:`PipelineStall`, naming the stages still running; a blocked task cannot be
cancelled, so the runtime is marked broken (:class:`lscem.runtime.RuntimeBroken` from
then on) and only a new process recovers.

Kernel arguments are listed once, in :data:`KERNEL_ARGS` (the kernels' parameter
order); the emulated pipeline appends each channel end's buffer, count and capacity
(:data:`STAGE_CHANNELS`, target.h's CHAN_IN/CHAN_OUT).  Every launch checks the
kernel's argument count against the list, so a host and a kernel that drift apart fail
with the kernel's name rather than with a wrong image.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import pyopencl as cl

from .runtime import EmulatedChannel, Runtime

__all__ = ["KERNEL_ARGS", "STAGES", "STAGE_CHANNELS", "Launch", "Strategy", "NDRange",
           "EmulatedPipeline", "DevicePipeline", "PipelineStall", "strategy_for",
           "SAMPLE_BUDGET", "WATCHDOG_MIN_S", "WATCHDOG_S_PER_MSAMPLE", "wait_interruptibly"]

#: Kernel parameters in the kernels' order (kernels/raycast_*.cl).
KERNEL_ARGS: dict[str, tuple[str, ...]] = {
    "raycast": ("vol", "frame", "tf", "keys", "prev", "out", "counts"),
    "ray_setup": ("frame", "prev", "ray_begin", "ray_count", "counts"),
    "sample_fetch": ("vol", "frame", "keys", "ray_begin", "ray_count", "counts"),
    "composite": ("frame", "tf", "prev", "ray_begin", "ray_count", "counts"),
    "write_out": ("out", "ray_begin", "ray_count"),
}

#: The pipeline's stages, producers first.
STAGES = ("ray_setup", "sample_fetch", "composite", "write_out")

#: Channel ends of each stage, in the order of the emulated build's extra parameters.
STAGE_CHANNELS: dict[str, tuple[tuple[str, str], ...]] = {
    "ray_setup": (("rays", "write"),),
    "sample_fetch": (("rays", "read"), ("meta", "write"), ("samples", "write")),
    "composite": (("meta", "read"), ("samples", "read"), ("pixels", "write")),
    "write_out": (("pixels", "read"),),
}

#: Elements of the emulated sample channel per compute unit and tile (bounds its memory).
SAMPLE_BUDGET = 1 << 21

#: The device pipeline's watchdog: a frame may take WATCHDOG_MIN_S plus this much per
#: million samples before it counts as stalled.  Intel's FPGA emulator was measured at
#: 0.003-12 Msamples/s on 2 cores (docs/fpga.md: depth-1 channels are the slowest).
WATCHDOG_MIN_S = 60.0
WATCHDOG_S_PER_MSAMPLE = 400.0


class PipelineStall(RuntimeError):
    """A device pipeline's stage did not finish: named in the message."""


@dataclasses.dataclass
class Launch:
    """One frame (or accumulation update) to cast: buffers and sizes."""

    values: dict               #: build parameters
    buffers: dict              #: vol, frame, tf, keys, prev, out (cl.Buffer)
    width: int
    height: int
    steps: int                 #: bound of the steps any packet takes (march.h)
    samples: int               #: samples inside the volume (the watchdog's work estimate)
    wait_for: Any = None

    @property
    def per_row(self) -> int:
        return -(-self.width // self.values["LANES"])

    @property
    def packets(self) -> int:
        return self.per_row * self.height


def _args(kernel_name: str, bufs: dict, extra: dict) -> list:
    return [extra[a] if a in extra else bufs[a] for a in KERNEL_ARGS[kernel_name]]


def _check_arity(knl: cl.Kernel, name: str, args: list) -> None:
    n = knl.get_info(cl.kernel_info.NUM_ARGS)
    if n != len(args):
        raise TypeError(f"kernel {knl.function_name} takes {n} arguments, the host's list for "
                        f"{name} has {len(args)}: host and kernel disagree (lscem.launch."
                        f"KERNEL_ARGS, STAGE_CHANNELS)")


def wait_interruptibly(events) -> None:
    """Wait for ``events`` by polling, so that Ctrl-C (KeyboardInterrupt) reaches the
    caller during a long frame instead of after it (a blocking clWaitForEvents holds the
    interpreter); the kernels themselves cannot be stopped."""
    nap = 2e-5
    complete = cl.command_execution_status.COMPLETE
    for ev in events:
        while True:
            st = ev.command_execution_status
            if st == complete:
                break
            if st < 0:
                ev.wait()                       # raises the OpenCL error
                break
            time.sleep(nap)
            nap = min(nap * 2, 2.5e-4)      # a late wake-up costs at most ~0.25 ms


def _ms(events) -> float:
    start = min(e.profile.start for e in events)
    end = max(e.profile.end for e in events)
    return (end - start) * 1e-6


class Strategy:
    """How a frame's kernels are enqueued; see the module docstring."""

    name = ""
    kernel_file = ""

    def __init__(self, rt: Runtime):
        self.rt = rt

    def counter_slots(self, launch: Launch) -> int:
        """Slots of 4 ulong counters the instrumented build (COUNT_ACCESS=1) writes."""
        raise NotImplementedError

    def run(self, launch: Launch, counts) -> float:
        """Cast the frame; returns kernel milliseconds (profiling events)."""
        raise NotImplementedError

    def describe(self) -> dict:
        return {"strategy": self.name, "target": self.rt.target_define, "kernel_file": self.kernel_file}


class NDRange(Strategy):
    name = "ndrange"
    kernel_file = "raycast_ndrange.cl"

    def _global_size(self, launch):
        wx, wy = launch.values["WG_X"], launch.values["WG_Y"]
        return (-(-launch.per_row // wx) * wx, -(-launch.height // wy) * wy)

    def counter_slots(self, launch):
        gs = self._global_size(launch)
        return gs[0] * gs[1]

    def run(self, launch, counts):
        self.rt.check_usable()
        v = launch.values
        knl = self.rt.kernel(self.kernel_file, v, "raycast")
        args = _args("raycast", launch.buffers, {"counts": counts})
        _check_arity(knl, "raycast", args)
        ev = knl(self.rt.queue, self._global_size(launch), (v["WG_X"], v["WG_Y"]), *args,
                 wait_for=launch.wait_for)
        self.rt.queue.flush()
        wait_interruptibly([ev])
        return _ms([ev])


class EmulatedPipeline(Strategy):
    """The pipeline on a device without channels: stages in sequence per tile."""

    name = "emulated-pipeline"
    kernel_file = "raycast_pipeline.cl"

    def __init__(self, rt):
        super().__init__(rt)
        self._channels: dict[tuple, Any] = {}

    def counter_slots(self, launch):
        return len(STAGES) * launch.values["NUM_CU"]

    def _channel_sizes(self, values) -> dict[str, int]:
        """Element bytes of each channel (sizeof of packet_t, floatL, pixels_t), asked of
        the device."""
        # CHANNELS > 1: samples carry every channel's, pixels the grey modes' planes
        key = ("sizes", values["LANES"], values.get("SHADE", 0), values.get("CHANNELS", 1),
               values["MODE"] == "alpha")
        if key not in self._channels:
            out = cl.Buffer(self.rt.context, cl.mem_flags.WRITE_ONLY, size=12)
            self.rt.kernel(self.kernel_file, values, "channel_sizes")(
                self.rt.queue, (1,), (1,), out)
            host = np.empty(3, np.uint32)
            cl.enqueue_copy(self.rt.queue, host, out).wait()
            sp, ss, sx = (int(x) for x in host)
            self._channels[key] = {"rays": sp, "meta": sp, "samples": ss, "pixels": sx}
        return self._channels[key]

    def _channels_for(self, values, tile: int, steps: int) -> dict[str, EmulatedChannel]:
        num_cu = values["NUM_CU"]
        per_cu = -(-tile // num_cu)
        # the element sizes are part of the key: a shaded frame's samples are wider
        # than an unshaded one's, and reusing the narrower buffers overruns them
        sizes = self._channel_sizes(values)
        key = (num_cu, tuple(sorted(sizes.items())), per_cu, steps)
        ch = self._channels.get(key)
        if ch is None:
            for k in [k for k in self._channels if k[0] != "sizes"]:
                del self._channels[k]
            ch = {name: EmulatedChannel(self.rt, name, sizes[name],
                                        per_cu * (steps if name == "samples" else 1), num_cu)
                  for name in ("rays", "meta", "samples", "pixels")}
            self._channels[key] = ch
        return ch

    def run(self, launch, counts):
        self.rt.check_usable()
        v = launch.values
        ncu = v["NUM_CU"]
        npackets, steps = launch.packets, launch.steps
        tile = max(ncu, min(npackets, ncu * max(1, SAMPLE_BUDGET // max(steps, 1))))
        tile = -(-tile // ncu) * ncu
        ch = self._channels_for(v, tile, steps)
        q = self.rt.queue
        for x in ch.values():
            x.reset(q)
        kernels = {s: self.rt.kernel(self.kernel_file, v, s) for s in STAGES}
        events = []
        for begin in range(0, npackets, tile):
            extra = {"ray_begin": np.int32(begin), "ray_count": np.int32(min(tile, npackets - begin)),
                     "counts": counts}
            for stage in STAGES:
                args = _args(stage, launch.buffers, extra)
                for name, end in STAGE_CHANNELS[stage]:
                    args += ch[name].writer_args() if end == "write" else ch[name].reader_args()
                _check_arity(kernels[stage], stage, args)
                ev = kernels[stage](q, (ncu,), (1,), *args,
                                    wait_for=launch.wait_for if not events else None)
                if stage in ("ray_setup", "write_out"):
                    events.append(ev)
        q.flush()
        wait_interruptibly([events[-1]])
        for name in ("rays", "meta", "pixels"):
            ch[name].check(q, npackets)
        ch["samples"].check(q)
        return _ms(events)


class DevicePipeline(Strategy):
    """The pipeline on a device with channels: every replica a concurrent task."""

    name = "device-pipeline"
    kernel_file = "raycast_pipeline.cl"

    def __init__(self, rt, *, watchdog_s: float | None = None):
        super().__init__(rt)
        self.watchdog_s = watchdog_s
        #: fault injection for tests: stage -> packets added to its ray_count, so that
        #: it waits for (or leaves behind) elements its neighbour never sends (or takes)
        self.fault: dict[str, int] = {}

    def counter_slots(self, launch):
        return len(STAGES) * launch.values["NUM_CU"]

    def deadline_s(self, launch) -> float:
        if self.watchdog_s is not None:
            return float(self.watchdog_s)
        return WATCHDOG_MIN_S + WATCHDOG_S_PER_MSAMPLE * launch.samples / 1e6

    def run(self, launch, counts):
        # one frame at a time per runtime: frames of the same program share its channels
        with self.rt.device_pipeline_lock:
            self.rt.check_usable()
            return self._run(launch, counts)

    def _run(self, launch, counts):
        v = launch.values
        ncu = v["NUM_CU"]
        count = launch.packets
        events: dict[tuple[str, int], cl.Event] = {}
        # consumers first: each blocks on an empty channel until its producer starts
        for stage in reversed(STAGES):
            extra = {"ray_begin": np.int32(0),
                     "ray_count": np.int32(count + self.fault.get(stage, 0)),
                     "counts": counts}
            args = _args(stage, launch.buffers, extra)
            for c in range(ncu):
                knl = self.rt.kernel(self.kernel_file, v, f"{stage}_{c}")
                _check_arity(knl, stage, args)
                q = self.rt.stage_queue(stage, c)
                knl.set_args(*args)     # captured at enqueue (under the runtime's lock)
                events[(stage, c)] = cl.enqueue_nd_range_kernel(
                    q, knl, (1,), (1,), wait_for=launch.wait_for)
                q.flush()
        self._watch(events, self.deadline_s(launch))
        return _ms(events.values())

    def _watch(self, events, deadline_s: float) -> None:
        t_end = time.monotonic() + deadline_s
        nap = 1e-4
        complete = cl.command_execution_status.COMPLETE
        while True:
            status = {k: e.command_execution_status for k, e in events.items()}
            failed = {k: s for k, s in status.items() if s < 0}
            if failed:
                (stage, c), s = next(iter(failed.items()))
                msg = (f"pipeline stage {stage}_{c} failed on {self.rt.info.device!r} "
                       f"(OpenCL status {s})")
                if not all(x == complete or x < 0 for x in status.values()):
                    self.rt.broken = msg + "; the other stages may wait on it forever"
                raise PipelineStall(msg)
            if all(s == complete for s in status.values()):
                return
            if time.monotonic() > t_end:
                break
            time.sleep(nap)
            nap = min(nap * 2, 0.005)
        running = [f"{s}_{c}" for s in STAGES for (st, c) in sorted(events) if st == s
                   and status[(st, c)] != complete]
        done = [f"{s}_{c}" for s in STAGES for (st, c) in sorted(events) if st == s
                and status[(st, c)] == complete]
        first = running[0].rsplit("_", 1)[0]
        msg = (f"pipeline stalled on {self.rt.info.device!r}: stage {first} did not finish "
               f"within {deadline_s:g} s (still running: {', '.join(running)}; finished: "
               f"{', '.join(done) or 'none'}); {first} waits on a channel that its neighbour "
               f"never fills or drains")
        self.rt.broken = msg + " (its tasks cannot be cancelled)"
        raise PipelineStall(msg + ". Blocked tasks cannot be cancelled: this OpenCL runtime "
                            "is unusable now; start a new process")


def strategy_for(rt: Runtime, variant: str, **kw) -> Strategy:
    """The strategy for ``variant`` on the device of ``rt``."""
    if variant == "ndrange":
        return NDRange(rt)
    if variant != "pipeline":
        raise ValueError(f"unknown variant {variant!r}")
    if rt.target == "INTEL_FPGA":
        return DevicePipeline(rt, **kw)
    if rt.target == "XILINX_FPGA":
        raise NotImplementedError("the Vitis device pipeline (one queue per compute unit, "
                                  "pipes) is not implemented: XILINX_FPGA builds are "
                                  "checked offline only")
    return EmulatedPipeline(rt)

