"""``dnctl train DATASET... [--horizon T] --out MODEL.pt [--report DIR]`` and ``dnctl model info MODEL.pt``."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from tools import argtypes
from tools.argtypes import positive_int


# TrainConfig fields that have a flag of their own; the others are set with --set train.KEY=VALUE.
TRAIN_FLAGS = (("horizon", argtypes.horizon, "frames ahead T, 1..120; the paper: 10"),
               ("epochs", positive_int, "most epochs"), ("batch_size", argtypes.batch_size, "samples per step, >= 2"),
               ("learning_rate", argtypes.positive_float, "Adam learning rate"),
               ("patience", positive_int, "epochs without improvement before stopping"),
               ("seed", argtypes.seed, "random seed"),
               ("threads", positive_int, "torch threads"),
               ("max_minutes", argtypes.positive_float, "training time budget, minutes"),
               ("validation_fraction", argtypes.fraction, "share held out, in (0, 1)"),
               ("validation_chunk_s", argtypes.positive_float, "length of held-out chunks, s"),
               ("predicted_steps", positive_int, "images predicted on the way to t+T, 1..T (the last at t+T); "
                                                 "the paper: 1"))
FLAG_ALIASES = {"horizon": ("-T",)}


def register(subparsers, common) -> None:
    from model.config import TrainConfig  # torch-free (model.train imports torch: only inside run_train)
    defaults = TrainConfig.__dataclass_fields__
    parser = subparsers.add_parser(
        "train", parents=[common], help="train a Dynamics-Net from recordings and export it (TorchScript)",
        description="Train a Dynamics-Net on one or more recordings (random torque, `dnctl record`), hold out "
                    "chunks of the recording by time for validation, and export the best model with its "
                    "metadata. A checkpoint is written after every epoch (--resume continues from it).")
    parser.add_argument("datasets", nargs="+", metavar="DATASET", help="recording directories")
    parser.add_argument("--out", required=True, metavar="MODEL.pt", help="exported model file")
    parser.add_argument("--report", metavar="DIR", help="write figures and metrics.json here")
    parser.add_argument("--checkpoint", metavar="FILE", help="checkpoint file (default: MODEL.pt.ckpt)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint if there is one")
    for name, kind, text in TRAIN_FLAGS:
        parser.add_argument(f"--{name.replace('_', '-')}", *FLAG_ALIASES.get(name, ()), type=kind, default=None,
                            help=f"{text} (default: train.{name} of the config, {defaults[name].default})")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=run_train)

    model = subparsers.add_parser("model", help="exported models")
    model_commands = model.add_subparsers(dest="model_command", metavar="COMMAND")
    model_commands.required = True
    info = model_commands.add_parser("info", parents=[common], help="what an exported model was trained for")
    info.add_argument("path", metavar="MODEL.pt")
    info.add_argument("--json", action="store_true", help="the metadata as JSON")
    info.set_defaults(run=run_info)


def _check_writable(directory: Path, what: str, path) -> None:
    """Create ``directory`` and write a file there, so that a training run cannot fail at its first
    checkpoint or its export after minutes of work; TrainingError naming ``what``, ``path`` and the reason."""
    import tempfile

    from model.train import TrainingError

    try:
        directory.mkdir(parents=True, exist_ok=True)
        # a real file, not os.access: a read-only file system refuses root too
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as error:
        if isinstance(error, FileExistsError):  # mkdir's word for a file standing in the path
            where, reason = error.filename or directory, "not a directory"
        elif directory.is_dir():  # it exists: the file could not be made there (/proc says "No such file")
            where, reason = directory, f"a file cannot be created there ({error.strerror or error})"
        else:
            where, reason = directory, error.strerror or str(error)
        raise TrainingError(f"cannot write {what} {path}: {where}: {reason}; choose a place you can write "
                            "(your home, for example; docs/install.md)") from error


def _lower(percent: float) -> str:
    """"42 % lower", or "12 % higher" for a model worse than copying the current image."""
    return f"{abs(percent):.0f} % {'lower' if percent >= 0 else 'higher'}"


def _refuse_overwriting(args, checkpoint: str) -> None:
    """Outputs that would destroy an input or each other: TrainingError before any work."""
    from model.recording_format import META_FILE
    from model.train import TrainingError

    outputs = {"--out": Path(args.out), "the checkpoint": Path(checkpoint)}
    if args.report:
        outputs["--report"] = Path(args.report)
    if outputs["--out"].resolve() == outputs["the checkpoint"].resolve():
        raise TrainingError(f"--out and --checkpoint are the same file ({args.out}): the model would replace the "
                            "checkpoint")
    for dataset in args.datasets:
        recording = Path(dataset).resolve()
        if not (recording / META_FILE).exists():
            continue  # not a recording at all: opening it says so
        for what, path in outputs.items():
            resolved = path.resolve()
            if resolved == recording or recording in resolved.parents:
                raise TrainingError(f"{what} {path} is inside the recording {dataset}: training would overwrite "
                                    "it; write outputs elsewhere")


def run_train(args) -> int:
    import dataclasses

    from model.dataset import open_dataset
    from model.export import export_model
    from model.loading import describe_set, replace_refusal
    from model.net import describe_steps
    from model.train import StopReason, TrainingData, TrainingError, train
    from tools.cli import load_config_from

    flags = {name: getattr(args, name) for name, _, _ in TRAIN_FLAGS if getattr(args, name) is not None}
    config = dataclasses.replace(load_config_from(args).train, **flags)
    checkpoint = args.checkpoint or f"{args.out}.ckpt"
    _refuse_overwriting(args, checkpoint)
    if Path(args.out).is_dir():
        raise TrainingError(f"--out {args.out} is a directory: give the model's file name, e.g. "
                            f"{Path(args.out) / 'model.pt'}")
    outputs = [("--out", args.out, "model")]
    if not (args.resume and Path(checkpoint).exists()):  # one to resume from is read first, and judged then
        outputs.append(("the checkpoint", checkpoint, "checkpoint"))
    for option, path, kind in outputs:
        refusal = replace_refusal(path, kind)
        if refusal:  # before the minutes of training, not at their end
            raise TrainingError(f"{option}: {refusal}")
    _check_writable(Path(args.out).absolute().parent, "the model (--out)", args.out)
    _check_writable(Path(checkpoint).absolute().parent, "the checkpoint", checkpoint)
    if args.report:
        _check_writable(Path(args.report).absolute(), "the report (--report)", args.report)
    if not args.resume and Path(checkpoint).exists():
        print(f"note: replacing the checkpoint {checkpoint} of an earlier run (--resume would continue it)",
              file=sys.stderr)
    started = time.monotonic()
    datasets = [open_dataset(path) for path in args.datasets]
    for path, dataset in zip(args.datasets, datasets):
        integrity = dataset.integrity
        if (integrity.live or not integrity.closed_cleanly or integrity.corrupt_records or integrity.torn_bytes
                or integrity.problems):
            # Said before the minutes of training: a live recording trains on its frames so far only, and
            # grows later (its hash changes, so --resume refuses it then).
            print(f"note: {path}: {integrity.describe()}; training on its {len(dataset)} frames", file=sys.stderr)
    # A short recording (a first try) has too few chunks of the configured length to hold out about
    # validation_fraction of it with a test set: unless the length was asked for on this command line, shorter
    # chunks are held out, and the user is told.
    data = TrainingData(datasets, config, paths=args.datasets, shorten_chunks=args.validation_chunk_s is None)
    for warning in data.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if data.config.validation_chunk_s != config.validation_chunk_s:
        print(f"note: {len(data.binary) / data.facts.rate_hz:.1f} s of recording are too few chunks of "
              f"{config.validation_chunk_s:g} s (train.validation_chunk_s) to hold out about "
              f"{config.validation_fraction:.0%} in a selection and a test set: holding out chunks of "
              f"{data.config.validation_chunk_s:g} s instead (--validation-chunk-s sets it)", file=sys.stderr)
        config = data.config
    spec = data.spec
    print(f"{len(data.binary)} frames from {len(datasets)} recording(s) ({data.facts.scene or 'hardware'}): "
          f"{len(data.train_index)} training, {len(data.validation_index)} selection and "
          f"{len(data.test_index)} test samples; M = {spec.num_actuators}, C = {spec.channels}, "
          f"T = {spec.horizon}{describe_steps(spec.steps)}, tau_max = {data.facts.tau_max} Nm "
          f"(prepared in {time.monotonic() - started:.1f} s)",
          flush=True)
    began = time.time()
    try:
        result = train(data, config, checkpoint=checkpoint, resume=args.resume, progress=not args.quiet)
    except KeyboardInterrupt:
        saved = Path(checkpoint)
        if saved.exists() and (args.resume or saved.stat().st_mtime >= began):
            print(f"training interrupted; the checkpoint {checkpoint} keeps the last finished epoch: run the same "
                  "command with --resume to continue", file=sys.stderr)
        else:
            print("training interrupted before its first epoch finished: nothing was kept", file=sys.stderr)
        raise
    try:
        path = export_model(result.net, result.metadata, args.out, compiled=result.compiled)
    except (OSError, RuntimeError) as error:  # torch.jit.save raises RuntimeError for files it cannot write
        raise TrainingError(f"cannot write the model {args.out}: {error}; the checkpoint {checkpoint} keeps the "
                            f"run: add --resume --checkpoint {checkpoint} and another --out") from error
    summary = result.figures.summary()
    resumed = f" ({result.resumed_epochs} from the checkpoint)" if result.resumed_epochs else ""
    epochs = len(result.history)
    why = "the epoch limit" if result.stopped_because is StopReason.EPOCHS else result.stopped_because.value
    print(f"trained {epochs} epoch{'' if epochs == 1 else 's'}{resumed} in {result.seconds:.1f} s "
          f"({result.seconds / 60:.1f} min, {why}), kept epoch {result.best_epoch}")
    if result.stopped_because is StopReason.TIME_BUDGET:
        print(f"to train on: the same command with --resume and a larger --max-minutes (the checkpoint "
              f"{checkpoint} keeps the run)")
    print(f"held out ({summary.samples} samples, {describe_set(summary.held_out_set)}): loss "
          f"{summary.loss_mean:.4f}; chamfer {summary.chamfer_mean:.1f} px vs copy-current "
          f"{summary.copy_mean:.1f} px ({_lower(100 * summary.gain_over_copy)}) and mean image "
          f"{summary.mean_mean:.1f} px")
    if summary.gain_over_copy < 0:
        print("warning: this model predicts the held-out images worse than copying the current image: record "
              "longer (the paper: 6 minutes) or train longer before controlling with it", file=sys.stderr)
    print(f"model: {path}")
    if args.report:
        from model.report import write_report
        files = write_report(result, args.report, extra={"wall_seconds": time.monotonic() - started})
        print(f"report: {', '.join(str(f) for f in files)}")
    return 0


def run_info(args) -> int:
    from drivers.config import describe_reverse, describe_zeros
    from model.loading import chamfer_gain, describe_set, read_identity
    from model.net import describe_steps

    metadata, weights = read_identity(args.path)  # one load for both
    if args.json:
        json.dump(json.loads(metadata.to_json()), sys.stdout, indent=1, sort_keys=True)
        print()
        return 0
    lines = [f"model       {args.path}",
             f"horizon     T = {metadata.horizon} frames at {metadata.rate_hz:g} Hz "
             f"({metadata.horizon / metadata.rate_hz:.2f} s ahead)"
             + describe_steps(metadata.steps),
             f"actuators   M = {metadata.num_actuators}, tau_max = {list(metadata.tau_max)} Nm"
             + (f", reverse = {describe_reverse(metadata.reverse)}" if metadata.reverse else "")
             + (f", zeros = {describe_zeros(metadata.zero_offset_rad)}" if metadata.zero_offset_rad else ""),
             f"input       {metadata.channels} channels ({'with' if metadata.use_depth else 'no'} depth), "
             f"{metadata.image_size}x{metadata.image_size}, {metadata.feature_size} features",
             f"loss        MSE vs 1 - tanh({metadata.beta:g} DT(target))",
             "perception  " + ", ".join(f"{k}={v}" for k, v in vars(metadata.perception).items())]
    for dataset in metadata.datasets:
        lines.append(f"dataset     {dataset.path} ({dataset.frames} frames, {dataset.scene or 'hardware'}, "
                     f"sha256 {dataset.sha256[:12]})")
    if metadata.metrics is not None:
        m = metadata.metrics
        gain = 100 * chamfer_gain(m.chamfer, m.copy_chamfer)
        lines.append(f"held out    {m.samples} samples ({describe_set(m.held_out_set)}): loss {m.loss:.4f}, "
                     f"chamfer {m.chamfer:.1f} px (copy-current {m.copy_chamfer:.1f}, {_lower(gain)}; mean "
                     f"image {m.mean_chamfer:.1f})")
    if metadata.training is not None:
        t = metadata.training
        lines.append(f"training    {t.epochs} epochs (kept {t.best_epoch}) in {t.duration_s:.0f} s, seed {t.seed}, "
                     f"{t.train_samples} samples, torch {t.torch_version}, {t.created_utc}")
    # the file's own hash differs between two exports of the same weights (names, metadata, times inside)
    lines.append(f"weights     sha256 {weights[:12]} (the same trained weights in any file)")
    print("\n".join(lines))
    return 0
