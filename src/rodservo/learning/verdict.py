"""Is a trained feature model usable by `rodservo run`? The verdict `rodservo train` prints at its end.

`run` loads a model through `rodservo.models.load_for_config`, which refuses a model whose own
validation figures widen the loop's out-of-training-data limit, max(features.max_reconstruction_px,
2 x val_p99, 3 x val_mean), beyond `MAX_RECONSTRUCTION_PX` (30 px: a model that coarse cannot
tell trained shapes from unseen ones). `model_verdict` applies the very same check
(`rodservo.config.caps.check_model_validation_figures`) to the model just trained, and says
why and how many samples it needs when it fails.

How many samples: `MIN_SAMPLES` (`rodservo.models`) is the smallest collection *as the arms make it*
(a sample every 0.1 s of the walk at full speed, the image pipeline's centerlines from the webcam) from
which the default training gave a usable model, measured as validation error against sample count on the
two fake UR controllers (docs/first_day.md, `bench/fake_arm_collection.sh`, `bench/sample_count.py`). A count
measured on the simulator's fast path, a sample every 0.3 s of the walk, covers three times as much of the
workspace per sample: the DAE needs more samples from the arms (the same 3000 true centerlines: usable at 0.3 s a
sample, not at 0.1 s; issue 30).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rodservo.models import MIN_SAMPLES, RECOMMENDED_SAMPLES  # noqa: F401 - the measured counts, named here too


@dataclass
class Verdict:
    usable: bool
    line: str  # one line: "model usable by 'rodservo run': ..." or "model NOT usable by 'rodservo run': ..."
    limit_px: float  # the out-of-training-data limit this model's figures ask for [px]


def model_verdict(meta: dict, n_samples: int, default_limit_px: float | None = None, kind: str = "dae") -> Verdict:
    """The verdict on a model (`kind` 'dae' or 'pca') with metadata `meta` (its ``val_mean_px`` /
    ``val_p99_px``) trained on `n_samples` samples: the check `run` applies when it loads the model,
    in one line, with the reason and the samples needed when it fails. `default_limit_px`: the
    config's ``features.max_reconstruction_px`` (default: the schema's)."""
    from rodservo.config.caps import MAX_RECONSTRUCTION_PX, check_model_validation_figures
    from rodservo.errors import InputError

    if default_limit_px is None:
        from rodservo.config.schema import FeaturesConfig

        default_limit_px = FeaturesConfig().max_reconstruction_px
    mean, p99 = float(meta.get("val_mean_px", 0.0)), float(meta.get("val_p99_px", 0.0))
    limit = max(default_limit_px, 3.0 * mean, 2.0 * p99)
    figures = f"validation mean {mean:.2f} px, p99 {p99:.2f} px"
    few = kind == "dae" and n_samples < MIN_SAMPLES
    try:
        check_model_validation_figures(meta, "model")
    except InputError:
        more = (f"collect at least {MIN_SAMPLES} samples (the measured minimum for the DAE from the arms, "
                f"{RECOMMENDED_SAMPLES} leave a margin; this one had {n_samples}) and train again, or train a PCA "
                f"model now (--features pca)" if few else
                "more samples, or more epochs (--epochs, --patience), or a larger --p")
        return Verdict(False, f"model NOT usable by 'rodservo run': {figures} widen the out-of-training-data limit "
                              f"to {limit:.1f} px, at most {MAX_RECONSTRUCTION_PX:g} px allowed; {more}", limit)
    note = "" if limit <= default_limit_px else \
        f" (coarse: it widens the out-of-training-data limit from {default_limit_px:g} to {limit:.1f} px)"
    if few:
        note += f"; fewer samples than the measured minimum ({n_samples} < {MIN_SAMPLES}): check it in a dry run"
    return Verdict(True, f"model usable by 'rodservo run': {figures}, out-of-training-data limit {limit:.1f} px "
                         f"(at most {MAX_RECONSTRUCTION_PX:g}){note}", limit)


def next_command(verdict: Verdict, args, n_samples: int, meta: dict | None = None, kind: str = "dae",
                 collected_with: list[str] | None = None) -> str:
    """The command to run after `rodservo train` (args: its --data, --out, --config): the run with this
    model when it is usable, else a longer collection into the same folder (``--resume`` keeps what
    is there) and the training again — and, for a DAE from a small collection, a PCA model now.
    `collected_with`: the collection's device options (its manifest's), carried on to `run` and `collect`."""
    from rodservo.streams import shell_word

    conf = args.config or "dual_ur5.yaml"
    carried = [str(w) for w in collected_with or []]
    pairs = list(zip(carried[::2], carried[1::2], strict=False))
    carried = [w for flag, value in pairs if not (flag == "--set" and value.startswith("features.model="))
               for w in (flag, value)]
    sim = " --driver sim" if (meta or {}).get("driver") == "sim" and "--driver" not in carried else ""
    more = "".join(f" {shell_word(w)}" for w in carried)
    on_sim = bool(sim) or ("--driver", "sim") in pairs
    out, data = shell_word(str(args.out)), shell_word(str(args.data))
    if verdict.usable:
        return (f"rodservo run --config {shell_word(conf)} --set features.model={out}{sim}{more}   "
                f"(records the target, then servos" + ("; without --driver sim: the arms)" if on_sim else
                                                        "; moves the arms: add --driver sim for a dry run first)"))
    want = max(RECOMMENDED_SAMPLES, 2 * n_samples)
    line = (f"rodservo collect --config {shell_word(conf)} --samples {want} --out {data} --resume{sim}{more}   "
            f"(keeps the {n_samples} samples there; then this train command again)")
    if kind == "dae" and n_samples < MIN_SAMPLES:
        line += (f"; or now: rodservo train --data {data} --config {shell_word(conf)} --out {out} --features pca   "
                 f"(seconds)")
    return line


def from_sim_verdict(meta: dict, n_samples: int, default_limit_px: float | None = None,
                     first_frame_error_px: float | None = None) -> Verdict:
    """The verdict on a model made by `rodservo train --from-sim`: the same check as `model_verdict` on its
    simulated validation set (what `run` applies when it loads the model), with the advice for a simulated
    training set (more simulated shapes or epochs, no collection); and, when the rod was measured in the
    camera's first frames, their centerline's reconstruction error against the model's
    out-of-training-data limit (`first_frame_error_px`): above it, `run` would hold on the first frame."""
    from rodservo.config.caps import MAX_RECONSTRUCTION_PX

    v = model_verdict(meta, n_samples, default_limit_px, kind="dae-sim")
    if not v.usable:
        head = v.line.split("; more samples")[0]
        return Verdict(False, f"{head}; simulate more shapes (--samples, default 16000) or train longer (--epochs, "
                              f"--max-minutes)", v.limit_px)
    if first_frame_error_px is not None:
        if not (np.isfinite(first_frame_error_px) and first_frame_error_px <= v.limit_px):
            return Verdict(False, f"model NOT usable by 'rodservo run': the rod in the camera's first frames is "
                                  f"outside "
                                  f"its training data (reconstruction error {first_frame_error_px:.1f} px > the limit "
                                  f"{v.limit_px:.1f} px, at most {MAX_RECONSTRUCTION_PX:g}); check rod.length, the "
                                  f"workspace and the gripper distance against the rig, or measure the rod again "
                                  f"(--rod-length-px)", v.limit_px)
        return Verdict(True, f"{v.line}; the first frames' rod {first_frame_error_px:.2f} px from the model",
                       v.limit_px)
    return v
