"""The command line's shared rules: one error line, exit status 2, JSON only on stdout."""

import json

from zenith_astrometry.cli import main


def test_user_error_is_one_line_and_exit_2(capsys, tmp_path):
    bad = tmp_path / "stars.csv"
    bad.write_text("this is\nnot a star table\n")
    rc = main(["fit-stars", str(bad), "--json"])
    out, err = capsys.readouterr()
    assert rc == 2
    assert len(err.strip().splitlines()) == 1
    assert err.startswith("zenith-astrometry fit-stars: error:")
    # under --json the same line, as the one JSON document on stdout
    assert json.loads(out) == {"error": err.strip(), "command": "fit-stars"}


def test_json_is_one_document(capsys):
    from helpers import need_catalogue

    need_catalogue()
    rc = main(["stars", "--site=-33.9,-70.7,2500", "--time", "2024-03-01T03:00:00",
               "--radius", "0.3", "--json"])
    out, _ = capsys.readouterr()
    assert rc == 0
    doc = json.loads(out)
    assert set(doc) >= {"stars", "catalog"}
