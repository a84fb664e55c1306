"""Probe a real Kinova Gen2 arm through Kinova's SDK: read-only, moves nothing, switches nothing.

    python examples/probe_arm.py [--sdk-dir DIR]      # default $KINOVA_SDK_DIR, then the loader's path

Prints the SDK's library and each arm's serial, model, firmware and joint angles. Without an SDK or an arm it
says so in one line and exits non-zero (2: no arm), as `bcil hw probe` does. docs/hardware.md has the next steps.
"""

from __future__ import annotations

import argparse
import sys

from kinova_bcil.drivers.kinova_sdk.binding import LibraryNotFound, NoDevice, meaning
from kinova_bcil.tasks.hw import probe


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sdk-dir", default=None, help="folder of Kinova's SDK libraries")
    a = p.parse_args(argv)
    try:
        rep = probe(a.sdk_dir)
    except NoDevice as e:
        print(f"no Kinova arm found: Kinova error {e.code}, {meaning(e.code)}", file=sys.stderr)
        return 2
    except LibraryNotFound as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"library: {rep.library} (API {rep.api_version}, RS-485 calls: {rep.flavour})")
    for d in rep.devices:
        angles = " ".join(f"{t:.1f}" for t in d.theta_deg)
        print(f"arm {d.serial}: {d.model}, firmware {d.firmware}, joint angles (deg) {angles}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
