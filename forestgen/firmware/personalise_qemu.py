"""Proof that the personalisation task never delays a tick: ``firmware_sim/mains/fg_personalise_qemu_main.c``
on qemu (``-M mps2-an386``, ``-icount shift=0``: one instruction = 1 ns of virtual time), the tick from
the SysTick interrupt, the task in thread mode (docs/personalise.md, "Never delaying a tick").

:func:`run_on_qemu` links the recording, base model, board key, normative table and configuration
into the image, runs it and returns what the device did plus the ISR's deadline statistics.
:class:`FlashModel` sets the simulated flash's geometry, banks and stalls ("Flash stalls");
:data:`STM32F4_WORST` is the STM32F4's datasheet maximum with the tick out of the erased bank;
:data:`STM32F405_SINGLE_BANK` a single-bank part (the deferred install).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..codegen.export import load_export, read_manifest
from ..core.errors import VerificationError
from ..core.paths import firmware_dir, monocypher_dir, runtime_dir
from ..device.personalise import EVENTS, REASONS, PersonaliseConfig, render_normative
from ..target.boards import build_board_image
from ..update.blob import BaseAbi, base_identity
from ..update.provision import Provision
from .qemu import QEMU_BOARD, SYSTICK_NS, QemuTrace, build_example, run_qemu, run_replay, stage_model, write_replay_data

INSTR_PER_TICK = 100_000  # default tick period: fewer instructions than 1 ms of a 168 MHz M4 (~129 k at 1.3 CPI)
N_HEADER, N_COUNTERS, N_FLASH, MAX_EVENTS = 8, 14, 18, 64
TICK_US = 1000  # one tick = 1 ms of the device: stalls in µs become timer counts of the period


@dataclass(frozen=True)
class FlashModel:
    """The proof image's simulated flash (docs/personalise.md, "Flash stalls"): uniform sectors,
    ``[record 0][record 1][slot 0][slot 1]``, split into banks of ``bank_size`` bytes (0: none declared).
    ``tick_banks`` is the board descriptor given to the A/B layer (``fg_flash_t.tick_banks``: banks the
    tick reads outside the slots), ``tick_in_banks`` where the build really put the ISR, control law,
    walk and base tables (None: as declared). Every sector erase stalls its bank ``erase_us``, every
    32-bit word programmed ``word_us`` (the ISR waits if it reads that bank)."""

    sector_size: int = 4096
    slot_sectors: int = 4
    bank_size: int = 0
    tick_banks: int = 0
    tick_in_banks: int | None = None
    erase_us: int = 0
    word_us: int = 0
    prog_unit: int = 8

    def defines(self, reload: int) -> dict[str, str]:
        counts = lambda us: max(0, int(us) * int(reload) // TICK_US)  # noqa: E731
        inside = self.tick_banks if self.tick_in_banks is None else self.tick_in_banks
        return {"FG_PQ_SECTOR": f"{self.sector_size}u", "FG_PQ_SLOT_SECTORS": f"{self.slot_sectors}u",
                "FG_PQ_BANK_SIZE": f"{self.bank_size}u", "FG_PQ_TICK_BANKS": f"{self.tick_banks}u",
                "FG_PQ_TICK_IN_BANKS": f"{inside}u", "FG_PQ_ERASE_STALL": f"{counts(self.erase_us)}u",
                "FG_PQ_PROG_STALL": f"{counts(self.word_us * self.prog_unit // 4)}u", "FG_FLASH_SIM_STALL": ""}


# STM32F405/407 at 2.7-3.6 V, x32 parallelism, the datasheet's maxima (DS8626 Rev 12, Table 40 "Flash memory
# programming": a 128 KB sector erase 2 s, a 32-bit word 100 µs; the F42x's DS9405 is assumed the same, not
# checked: docs/personalise.md "Flash stalls"). One 128 KB sector per slot; slot 1 in its own bank (an F42x's
# bank 2), the tick (vector table, ISR, walk, base tables) in RAM: out of both.
STM32F4_WORST = FlashModel(sector_size=128 << 10, slot_sectors=1, bank_size=384 << 10, tick_banks=0,
                           erase_us=2_000_000, word_us=100)
# ... and the same table's typical figures (128 KB sector 1 s, word 16 µs).
STM32F4_TYPICAL = FlashModel(sector_size=128 << 10, slot_sectors=1, bank_size=384 << 10, tick_banks=0,
                             erase_us=1_000_000, word_us=16)
# A single-bank STM32F405/407 (one 1 MB bank: records, both slots and the tick's code in it), typical
# times: every install erases the bank the tick runs from, so the task defers it to the safe window.
STM32F405_SINGLE_BANK = FlashModel(sector_size=128 << 10, slot_sectors=1, bank_size=1 << 20, tick_banks=1,
                                   erase_us=1_000_000, word_us=16)


@dataclass(frozen=True)
class QemuPersonalise:
    """What the image reported."""

    ticks: int
    late: int  # ticks whose deadline was missed (next tick pending at ISR exit, or latency + ISR >= period)
    max_latency_instr: int  # tick -> ISR entry
    max_isr_instr: int  # ISR entry -> exit
    period_instr: int
    events: list[tuple[int, str]]  # (tick counter when fg_pers_step returned, event)
    counters: dict[str, Any]
    blobs: list[bytes]
    status: int
    erases: int = 0  # sector erases
    programs: int = 0  # program units
    stall_instr: int = 0  # total stall windows (flash busy)
    isr_stalled: int = 0  # ticks that waited for the flash (they read the busy bank)
    max_isr_stall_instr: int = 0
    first_erase_tick: int = 0  # tick counter at the first erase (the install's flash work begins)
    last_status: int = 0  # the task's last fit/install status (FG_ERR_BANK: an erase refused)
    # the deferred install of a single-bank part (docs/personalise.md "Single-bank parts")
    held: int = 0  # ticks served with the task's hold set (motor command forced to zero)
    late_held: int = 0  # late ones among them (they stall with the erase: expected; not in ``late``)
    motor_held: int = 0  # held ticks whose motor command was nonzero (must be 0)
    motor_stalled: int = 0  # ticks that waited for the flash with a nonzero motor command (must be 0)
    erases_unheld: int = 0  # erases of a bank the tick reads while the tick had not acknowledged the hold
    deferred: int = 0  # installs the task deferred (FG_PERS_EV_DEFERRED)
    pending: int = 0  # 1: an install still waited for its window at the end
    hold_first: int = 0  # first and last tick served with the hold set
    hold_last: int = 0
    model_held: int = 0  # held ticks whose model output was nonzero (the torque the hold kept off the motor)
    lost: int = 0  # SysTick firings lost in the stalls of held ticks (held + lost = the hold's length in periods)


def _c_array(ctype: str, name: str, values: Any) -> str:
    vals = [int(v) for v in np.asarray(values).reshape(-1)]
    lit = lambda v: "(-2147483647 - 1)" if v == -2**31 else str(v) + ("u" if ctype.startswith("uint") else "")  # noqa: E731
    body = ",\n".join(", ".join(lit(v) for v in vals[i : i + 16])
                      for i in range(0, max(len(vals), 1), 16))
    return f"const {ctype} {name}[{max(len(vals), 1)}] = {{\n{body or '0'}\n}};\n"


def _initialiser(value: Any) -> str:
    if isinstance(value, dict):
        return "{" + ", ".join(f".{k} = {_initialiser(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "{" + ", ".join(_initialiser(v) for v in value) + "}"
    return str(int(value))


def write_data(path: Path, cfg: PersonaliseConfig, base: Any, abi: BaseAbi, unit: Provision, table: np.ndarray,
               X: np.ndarray, reload: int, tau: np.ndarray | None = None, clinic_key: bytes | None = None) -> Path:
    """``fg_pq_data.c`` (everything the proof image links in) and the ``fg_normative.h`` it includes
    (:func:`forestgen.device.personalise.render_normative`: the table as the device has it in flash). ``tau``:
    the rig's torque channel per tick (int32 leaf Q, :func:`forestgen.device.personalise.rig_torque_q`), which
    the images' tick side passes to ``fg_pers_sample_rig``; None: no channel (``fg_pers_sample``).
    ``unit``'s provisioning record goes into its own section ``.fg_provision``: on the emulated targets it
    stands for the part's provisioning area (an STM32F4 build reads the OTP block instead, fg_pq_data.h);
    ``clinic_key``: the clinic's root key the task trusts (the export's NAME_trust.h key; None: none)."""
    if tau is not None and len(tau) != X.shape[0]:
        raise VerificationError(f"{len(tau)} torque samples for {X.shape[0]} ticks")
    tau_q = np.zeros(0, np.int64) if tau is None else np.asarray(tau, np.int64)
    if tau_q.size and (tau_q.min() < -2**31 or tau_q.max() > 2**31 - 1):
        raise VerificationError("the torque channel is an int32")
    base_id = base_identity([base], abi)
    path.with_name("fg_normative.h").write_text(render_normative(table, abi.leaf_frac_bits, (0, 0), "test table"))
    text = ("/* generated by forestgen.firmware.personalise_qemu: data of the personalisation proof image */\n"
            "#include \"fg_pq_data.h\"\n#include \"fg_normative.h\"\n"
            "const int16_t *const fg_pq_normative = fg_normative_torque;\n"
            f"const uint32_t fg_pq_n_ticks = {X.shape[0]}u, fg_pq_reload = {int(reload)}u;\n"
            f"const uint32_t fg_pq_base_n_nodes = {len(base.nodes)}u, fg_pq_base_n_trees = {int(base.n_trees)}u, "
            f"fg_pq_base_weight = {int(base.weight)}u, fg_pq_abi_id = {abi.abi_id}u;\n"
            + _c_array("int16_t", "fg_pq_X", X) + f"const uint32_t fg_pq_n_tau = {tau_q.size}u;\n"
            + _c_array("int32_t", "fg_pq_tau", tau_q) + _c_array("uint32_t", "fg_pq_base_nodes", base.nodes)
            + _c_array("uint32_t", "fg_pq_base_roots", base.roots)
            + "__attribute__((section(\".fg_provision\"), used)) " + _c_array("uint8_t", "fg_pq_provision",
                                                                               list(unit.record()))
            + f"const uint32_t fg_pq_has_clinic_key = {0 if clinic_key is None else 1}u;\n"
            + _c_array("uint8_t", "fg_pq_clinic_key", list(clinic_key or bytes(32)))
            + _c_array("uint8_t", "fg_pq_base_id", list(base_id))
            + f"const fg_pers_config_t fg_pq_cfg = {_initialiser(cfg.c_fields())};\n")
    path.write_text(text)
    return path


def run_on_qemu(cfg: PersonaliseConfig, base_segments: Sequence[Any], abi: BaseAbi, table: np.ndarray, unit: Provision,
                X: np.ndarray, work: Path | str, instr_per_tick: int = INSTR_PER_TICK,
                timeout_s: float = 300.0, flash: FlashModel = FlashModel(),
                tau: np.ndarray | None = None, request_tick: int | None = None) -> QemuPersonalise:
    """Build the proof image around ``X`` (ticks × features; ``tau``: the rig's torque per tick, which the
    ISR passes to ``fg_pers_sample_rig``; ``request_tick``: the tick at which the application consents
    to the install window, ``fg_pers_request_install``, else never) and run it on qemu."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    reload = max(2, int(instr_per_tick) // SYSTICK_NS)
    data = write_data(work / "fg_pq_data.c", cfg, base_segments[0], abi, unit, table, np.asarray(X, np.int16), reload,
                      tau)
    fw, mono = firmware_dir(), monocypher_dir()
    img = build_board_image(QEMU_BOARD, [fw / "mains" / "fg_personalise_qemu_main.c", fw / "fg_personalise.c",
                                         fw / "ab" / "fg_ab.c", fw / "ab" / "fg_flash_sim.c", fw / "fg_semihost.c",
                                         fw / "fg_mem.c", mono / "monocypher.c", data],
                            work / "build", board_sources=False, stack_size=16384,
                            include_dirs=[work, fw / "ab", runtime_dir(), mono], name="fg_personalise_qemu",
                            defines={**flash.defines(reload),
                                     **({} if request_tick is None else {"FG_PQ_REQUEST_TICK": f"{int(request_tick)}u"})})
    out = work / "fg_pq.bin"
    out.unlink(missing_ok=True)
    code = run_qemu(img.elf, work, timeout_s)
    if code != 0 or not out.is_file():
        raise VerificationError(f"the personalisation proof image exited with code {code}")
    w = np.fromfile(out, dtype="<u4")
    n_events, blob_bytes = int(w[5]), int(w[6])
    c = [int(v) for v in w[N_HEADER : N_HEADER + N_COUNTERS]]
    counters = {"cycles": c[0], "rejected": dict(zip(REASONS, c[1:7])), "skipped": c[7], "fitted": c[8],
                "installed": c[9], "confirmed": c[10], "rolled_back": c[11], "failed": c[12]}
    fl = [int(v) for v in w[N_HEADER + N_COUNTERS : N_HEADER + N_COUNTERS + N_FLASH]]
    ev_off = N_HEADER + N_COUNTERS + N_FLASH
    events = [(int(v) >> 8, EVENTS[int(v) & 0xFF]) for v in w[ev_off : ev_off + n_events]]
    raw = w[ev_off + MAX_EVENTS :].tobytes()[:blob_bytes]
    blobs, off = [], 0
    while off < len(raw):
        n = int.from_bytes(raw[off + 8 : off + 12], "little")
        blobs.append(raw[off : off + n])
        off += n
    return QemuPersonalise(int(w[0]), int(w[1]), int(w[2]) * SYSTICK_NS, int(w[3]) * SYSTICK_NS, reload * SYSTICK_NS,
                           events, counters, blobs, int(w[7]), fl[0], fl[1], fl[2] * SYSTICK_NS, fl[3],
                           fl[4] * SYSTICK_NS, fl[5], fl[6], *fl[7:18])


PERS_HEAD, PERS_MAX_EVENTS = 24, 32  # fg_board_replay.c's report "fg_fwp.bin" (FG_FIRMWARE_PERSONALISE)


@dataclass(frozen=True)
class QemuPersonalisingTrace:
    """The personalising firmware on qemu: the replay trace and what the task did."""

    trace: QemuTrace
    late: int  # ticks that ended with the next one already pending (fg_firmware_late)
    tick_max_counts: int  # longest tick, SysTick counts (25 MHz) from its firing to its end
    period_counts: int
    counters: dict[str, Any]
    last_status: int
    events: list[tuple[int, str]]  # (control steps when fg_pers_step returned, event)
    image: bytes  # the A/B layer's active image at the end (b"" when the base runs)
    stage_counts: tuple[int, int] = (0, 0)  # profile: SysTick counts in the sampler + output stage (sum, max)
    unfed: int = 0  # ticks that did not feed the watchdog (the background loop had not checked in)
    latch: tuple[int, int] = (0, 0)  # the persistent latch at the end: (latched, FG_CAUSE_* bits)
    latched_cycles: int = 0  # cycles the task left unused while the loop was latched


def qemu_personalise(export_dir: Path | str, name: str, raw: np.ndarray, mass_g: int, work: Path | str,
                     cfg: Any, table: np.ndarray, unit: Provision, in_isr: bool = False, profile: bool = False,
                     compiler: str = "gcc", timeout_s: float = 120.0, checkin_ticks: int | None = None
                     ) -> QemuPersonalisingTrace:
    """The example firmware built with ``PERSONALISE=1`` (``-DFG_FIRMWARE_PERSONALISE``) around the
    recording ``raw``: the tick (control step, the task's sampler, ``fg_pers_output``) in the SysTick
    ISR, ``fg_pers_step`` in the background loop (``in_isr``: inside the tick, the negative control;
    ``profile``: time the sampler + output stage; ``checkin_ticks``: FG_FIRMWARE_CHECKIN_TICKS, the
    watchdog's check-in window of the background loop).
    ``cfg``: a :class:`forestgen.device.personalise.PersonaliseConfig`; the base is the export's first segment."""
    work = Path(work)
    fp = load_export(Path(export_dir), name)
    model_dir = stage_model(Path(export_dir), name, work / "model")
    data = write_replay_data(raw, work / "fg_replay_data.c")
    (work / "pers").mkdir(parents=True, exist_ok=True)
    trusted = (read_manifest(Path(export_dir), name).get("trust") or {}).get("public_key")
    pers = write_data(work / "pers" / "fg_pq_data.c", cfg, fp.segments[0], BaseAbi.from_forest(fp), unit, table,
                      np.zeros((1, fp.n_features), np.int16), 1, clinic_key=bytes.fromhex(trusted) if trusted else None)
    elf = build_example(model_dir, name, work / "build", compiler=compiler, REPLAY_DATA=data.resolve(),
                        MASS_G=int(mass_g), PERSONALISE=1, PERS_DATA=pers.resolve(), MONO_DIR=monocypher_dir(),
                        PERS_IN_ISR=int(bool(in_isr)), PERS_PROFILE=int(bool(profile)),
                        **({} if checkin_ticks is None else {"CHECKIN": int(checkin_ticks)}))
    trace = run_replay(elf, work, np.asarray(raw).shape[0], ("fg_fwp.bin",), "personalising firmware", timeout_s)
    w = [int(v) for v in np.fromfile(work / "fg_fwp.bin", dtype="<u4")]
    c = w[3:16]
    counters = {"cycles": c[0], "rejected": dict(zip(REASONS, c[1:7])), "skipped": c[7], "fitted": c[8],
                "installed": c[9], "confirmed": c[10], "rolled_back": c[11], "failed": c[12]}
    events = [(v >> 8, EVENTS[v & 0xFF]) for v in w[PERS_HEAD : PERS_HEAD + w[17]]]
    o = PERS_HEAD + PERS_MAX_EVENTS
    image = np.asarray(w[o + 1 :], "<u4").tobytes()[: w[o]]
    return QemuPersonalisingTrace(trace, w[0], w[1], w[2], counters, w[16], events, image, (w[18], w[19]), w[20],
                                  (w[21], w[22]), w[23])
