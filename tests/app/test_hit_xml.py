"""`clear-study hit-xml`: ExternalQuestion XML for MTurk."""

import xml.etree.ElementTree as ET

from app.cli import main

NS = "{http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/2006-07-14/ExternalQuestion.xsd}"


def test_hit_xml_points_at_the_entry_page(capsys):
    assert main(["hit-xml", "--url", "https://study.example.org/base/?a=1", "--frame-height", "650"]) == 2
    capsys.readouterr()
    assert main(["hit-xml", "--url", "https://study.example.org/a&b/", "--frame-height", "650"]) == 0
    out = capsys.readouterr().out
    root = ET.fromstring(out.encode())
    assert root.tag == f"{NS}ExternalQuestion"
    assert root.find(f"{NS}ExternalURL").text == "https://study.example.org/a&b/study"
    assert root.find(f"{NS}FrameHeight").text == "650"
    assert "a&amp;b" in out


def test_default_frame_height_is_800(capsys):
    assert main(["hit-xml", "--url", "https://s.example.org"]) == 0
    assert "<FrameHeight>800</FrameHeight>" in capsys.readouterr().out


def test_bad_url_is_one_line_exit_2(capsys):
    assert main(["hit-xml", "--url", "not a url"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--url" in err
