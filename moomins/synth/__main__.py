"""Command line: ``python -m moomins.synth object=die instances=40 width=640 height=480 seed=0 out=DIR``."""

from __future__ import annotations

import sys
import time

from moomins.errors import run_command


def main(argv: list[str] | None = None) -> int:
    """Parse ``key=value`` options, generate the scene, print where it went. Returns the exit code."""
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help", "help") for a in argv):
        from moomins.synth.options import SynthOptions

        print(__doc__.strip())
        print(SynthOptions.__doc__)
        print("options:", ", ".join(f"{k}={v.default}" for k, v in SynthOptions.__dataclass_fields__.items()))
        return 0

    def generate() -> int:
        from moomins.synth.generate import generate_scene
        from moomins.synth.options import parse_args

        opts = parse_args(argv)
        t0 = time.perf_counter()
        out = generate_scene(**opts.to_json())
        print(f"wrote {opts.object} scene with {opts.instances} instances ({opts.width}x{opts.height}) "
              f"to {out} in {time.perf_counter() - t0:.1f} s")
        return 0

    return run_command(generate)


if __name__ == "__main__":
    sys.exit(main())
