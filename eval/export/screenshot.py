"""A PNG of the live viewer's page (``eval.viewer``) taken by headless Chromium.

    python -m eval.export.screenshot --policy policies/set_mixed --robots 4 --out docs/viewer.png
        [--command 0.5 0 0] [--seconds 3] [--width 1024 --height 640] [--chromium /usr/bin/chromium]

The team walks ``--seconds`` with ``--command`` (default 0.5 m/s forward), then stands still
while Chromium (Debian's package: ``apt-get install -y chromium``) opens the page on
127.0.0.1, renders it with its software WebGL (SwiftShader) and saves the screenshot.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile

from eval.cli import Defaults, add_policy_flags, open_policy, parse, wrote


def chromium_screenshot(url: str, out: str, width: int, height: int, chromium: str, wait_ms: int = 30000) -> None:
    """Save ``url`` as rendered by headless ``chromium`` to the PNG ``out``, ``wait_ms`` of the page's
    (virtual) time after it loads: the scene arrives over the page's websocket and SwiftShader
    draws it slowly on a busy CPU."""
    with tempfile.TemporaryDirectory() as profile:
        cmd = [chromium, "--headless", "--no-sandbox", "--hide-scrollbars", "--use-angle=swiftshader",
               "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", f"--user-data-dir={profile}",
               f"--window-size={width},{height}", f"--virtual-time-budget={wait_ms}",
               f"--screenshot={os.path.abspath(out)}", url]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if done.returncode != 0 or not os.path.exists(out):
        raise SystemExit(f"eval.export.screenshot: chromium failed ({done.returncode}): {done.stderr.strip()[-300:]}")


def shrink_png(path: str, colors: int) -> None:
    """Rewrite the PNG with a palette of ``colors`` (Pillow, matplotlib's dependency): a third the size."""
    from PIL import Image

    with Image.open(path) as im:
        small = im.convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)


def main(argv=None) -> str:
    from eval import viewer

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_policy_flags(p, Defaults(seconds=(3.0, 3.0), out="viewer.png", out_help="PNG file to write"), omit=("worlds",))
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--height", type=int, default=640)
    p.add_argument("--port", type=int, default=8095, help="port of the page while it is taken (default: 8095)")
    p.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    p.add_argument("--colors", type=int, default=128, help="palette size of the PNG, 0: full colour (default: 128)")
    p.add_argument("--wait-ms", type=int, default=30000, help="page time before the shot (default: 30000)")
    args = parse(p, "eval.export.screenshot", argv)
    if not os.path.exists(args.chromium):
        raise SystemExit("eval.export.screenshot: no chromium here; apt-get install -y chromium")
    from newtoncarry.overrides import parse_overrides

    policy = open_policy(args)
    try:
        env = viewer.live_env(policy, args.device, parse_overrides(args.overrides), robots=args.robots)
    except ValueError as e:
        raise SystemExit(f"eval.export.screenshot: {e}") from None
    server, loop = viewer.start(policy, env, "127.0.0.1", args.port, args.seed)
    try:
        for slider, value in zip(loop.controls.sliders, args.command or (0.5, 0.0, 0.0)):
            slider.value = value
        loop.run(max_steps=int(round(args.seconds / env.dt)))
        viewer.aim_camera(server, loop.live.body_poses()[loop.scene.payload][:3], env.num_robots)
        chromium_screenshot(viewer.url(server), args.out, args.width, args.height, args.chromium, args.wait_ms)
    finally:
        viewer.stop(server)
    if args.colors:
        shrink_png(args.out, args.colors)
    wrote(args.out)
    return args.out


if __name__ == "__main__":
    main()
