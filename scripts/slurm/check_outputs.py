"""What `make test-slurm` (scripts/slurm/test_slurm.sh) checks in the outputs of the SLURM jobs.

    python scripts/slurm/check_outputs.py datasets REFERENCE MERGED
        the dataset the array job's parts were merged into holds what one uninterrupted
        `datagen generate` wrote: the same sequences (every manifest entry equal, the shard
        file it lies in aside) and the same samples, every member byte-identical. Both are read
        sample by sample from their tar shards (the merged one may group the samples into other
        shard files: tar files are not compared), and every sample is decoded (strict).
    python scripts/slurm/check_outputs.py training OUT --steps N [--processes P]
        the training run finished: OUT/summary.json says N steps by P processes and
        OUT/model.safetensors loads with slamformer.checkpoint.load_pretrained.

Each prints what it checked; a difference is one FAIL line on stderr and exit code 1.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

MAX_LISTED = 20  # FAIL lines printed per check; the count says how many there were


def dataset_samples(dataset) -> tuple[dict, dict[str, dict[str, bytes]], list[str]]:
    """(the manifest, {sample key: {member: bytes}} over all its shards, problems: a key seen twice)."""
    from datagen.shards import iter_shard, read_manifest, shard_paths

    manifest = read_manifest(dataset)
    samples: dict[str, dict[str, bytes]] = {}
    problems = []
    for path in shard_paths(dataset, manifest):
        for sample in iter_shard(path):
            key = sample.pop("__key__")
            sample.pop("__url__", None)
            if key in samples:
                problems.append(f"{dataset}: sample {key} appears twice (again in {path.name})")
            samples[key] = sample
    return manifest, samples, problems


def compare_datasets(reference, merged) -> tuple[list[str], list[str]]:
    """(lines saying what was compared, problems): `merged` against `reference` (see the module doc)."""
    from datagen.shards import decode_sample

    ref_manifest, ref, problems = dataset_samples(reference)
    new_manifest, new, new_problems = dataset_samples(merged)
    problems += new_problems

    def entries(manifest) -> dict[str, dict]:
        return {s["id"]: {k: v for k, v in s.items() if k != "shard"} for s in manifest["sequences"]}

    ref_seqs, new_seqs = entries(ref_manifest), entries(new_manifest)
    for sid in sorted(ref_seqs.keys() - new_seqs.keys()):
        problems.append(f"{merged}: sequence {sid} is missing")
    for sid in sorted(new_seqs.keys() - ref_seqs.keys()):
        problems.append(f"{merged}: sequence {sid} is not in the reference")
    for sid in sorted(ref_seqs.keys() & new_seqs.keys()):
        differing = sorted(k for k in ref_seqs[sid].keys() | new_seqs[sid].keys()
                           if ref_seqs[sid].get(k) != new_seqs[sid].get(k))
        if differing:
            problems.append(f"{merged}: sequence {sid}: manifest entry differs in {', '.join(differing)}")
    for key in ("config_hash", "complete", "skipped", "errors", "planned_sequences"):
        if ref_manifest.get(key) != new_manifest.get(key):
            problems.append(f"{merged}: manifest '{key}' differs: {new_manifest.get(key)!r} "
                            f"(reference {ref_manifest.get(key)!r})")

    for key in sorted(ref.keys() - new.keys()):
        problems.append(f"{merged}: sample {key} is missing")
    for key in sorted(new.keys() - ref.keys()):
        problems.append(f"{merged}: sample {key} is not in the reference")
    members = 0
    for key in sorted(ref.keys() & new.keys()):
        a, b = ref[key], new[key]
        if a.keys() != b.keys():
            problems.append(f"{merged}: sample {key} has members {sorted(b)} (reference {sorted(a)})")
        for member in sorted(a.keys() & b.keys()):
            members += 1
            if a[member] != b[member]:
                problems.append(f"{merged}: sample {key} member {member} differs "
                                f"({len(b[member])} bytes, reference {len(a[member])})")
        try:
            decode_sample({"__key__": key, **b}, strict=True)
        except Exception as exc:  # noqa: BLE001 - a frame that does not decode is a finding, not a crash
            problems.append(f"{merged}: sample {key} does not decode: {exc}")
    frames = sum(s["num_frames"] for s in new_manifest["sequences"])
    said = [f"sequences: {len(new_seqs)} in the merged dataset, {len(ref_seqs)} in the reference "
            f"({', '.join(sorted(new_seqs))})",
            f"samples: {len(new)} in {len({s['shard'] for s in new_manifest['sequences']})} shards "
            f"(manifest: {frames} frames), {len(ref)} in the reference; {members} members compared byte for byte, "
            f"every merged sample decoded"]
    if not ref:
        problems.append(f"{reference}: the reference holds no samples")
    return said, problems


def check_training(out, steps: int, processes: int | None = None) -> tuple[list[str], list[str]]:
    """(lines saying what was checked, problems) for a finished training run in `out`."""
    out = Path(out)
    problems = []
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
    if summary is None:
        problems.append(f"{summary_path}: missing (the run did not finish)")
    else:
        if summary.get("steps") != steps:
            problems.append(f"{summary_path}: {summary.get('steps')} steps, expected {steps}")
        if processes is not None and summary.get("processes") != processes:
            problems.append(f"{summary_path}: {summary.get('processes')} processes, expected {processes}")
    weights = out / "model.safetensors"
    said = []
    if not weights.is_file():
        problems.append(f"{weights}: missing")
    else:
        from slamformer.checkpoint import load_pretrained

        try:
            model, report = load_pretrained(weights)
        except Exception as exc:  # noqa: BLE001 - reported as a failed check
            problems.append(f"{weights}: does not load: {type(exc).__name__}: {exc}")
        else:
            n = sum(p.numel() for p in model.parameters())
            said.append(f"weights: {weights} loads with load_pretrained ({report.size} model, {n} parameters)")
    if summary is not None:
        said.insert(0, f"summary: {summary.get('steps')} steps by {summary.get('processes')} processes, "
                       f"loss {summary.get('first_loss')} -> {summary.get('last_loss')}")
    return said, problems


def report(name: str, said: list[str], problems: list[str]) -> int:
    for line in said:
        print(f"  {name}: {line}")
    for line in problems[:MAX_LISTED]:
        print(f"FAIL {line}", file=sys.stderr)
    if len(problems) > MAX_LISTED:
        print(f"FAIL ... and {len(problems) - MAX_LISTED} more", file=sys.stderr)
    print(f"  {name}: {'OK' if not problems else f'{len(problems)} problem(s)'}")
    return 1 if problems else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="check_outputs.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("datasets", help="the merged dataset equals the reference")
    d.add_argument("reference")
    d.add_argument("merged")
    t = sub.add_parser("training", help="the training run finished")
    t.add_argument("out")
    t.add_argument("--steps", type=int, required=True)
    t.add_argument("--processes", type=int, default=None)
    args = p.parse_args(argv)
    if args.command == "datasets":
        return report("datasets", *compare_datasets(args.reference, args.merged))
    return report("training", *check_training(args.out, args.steps, args.processes))


if __name__ == "__main__":
    sys.exit(main())
