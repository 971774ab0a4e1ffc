"""Running the command line from tests on a config given as a dict."""

from __future__ import annotations

import json

from gearcap.cli import main


def enumerate_json(tmp_path, capsys, cfg: dict, family: str = "upper") -> dict:
    """``gearcap enumerate`` on ``cfg`` (written as a result file's inputs) with ``--json``: the parsed output."""
    src = tmp_path / "enumerate_config.json"
    src.write_text(json.dumps({"inputs": cfg}))
    assert main(["enumerate", str(src), "--family", family, "--no-progress", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    doc["_config_path"] = str(src)
    return doc


def enumerate_text(capsys, path: str, family: str = "upper") -> str:
    """The same run's table output."""
    assert main(["enumerate", path, "--family", family, "--no-progress"]) == 0
    return capsys.readouterr().out
