"""`clear-study hit-xml`: the ExternalQuestion XML that puts the study into an MTurk HIT."""

from __future__ import annotations

import argparse
import sys
from urllib.parse import urlsplit
from xml.sax.saxutils import escape

HELP = "print the MTurk ExternalQuestion XML for a server's public URL"
NAMESPACE = "http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/2006-07-14/ExternalQuestion.xsd"
ENTRY_PATH = "/study"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", required=True, help="the server's public base URL, e.g. https://study.example.org")
    parser.add_argument("--frame-height", type=int, default=800,
                        help="height of the HIT's frame in pixels (0 = the whole window; default 800)")


def external_question_xml(base_url: str, frame_height: int = 800) -> str:
    """ExternalQuestion XML whose ExternalURL is the entry page under ``base_url``.

    Raises ValueError for a URL that is not http(s) with a host, or has a query or fragment
    (MTurk appends its own query string).
    """
    parts = urlsplit(base_url.strip())
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"--url must be an http(s) URL with a host, got {base_url!r}")
    if parts.query or parts.fragment:
        raise ValueError(f"--url must not have a query or fragment (MTurk adds its own): {base_url!r}")
    if not 0 <= frame_height <= 10000:
        raise ValueError(f"--frame-height must be between 0 and 10000, got {frame_height}")
    entry = base_url.strip().rstrip("/") + ENTRY_PATH
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<ExternalQuestion xmlns="{NAMESPACE}">\n'
        f"  <ExternalURL>{escape(entry)}</ExternalURL>\n"
        f"  <FrameHeight>{frame_height}</FrameHeight>\n"
        "</ExternalQuestion>\n"
    )


def run(args: argparse.Namespace) -> int:
    xml = external_question_xml(args.url, args.frame_height)
    if urlsplit(args.url.strip()).scheme != "https":
        print("hit-xml: note: MTurk accepts only https ExternalURLs", file=sys.stderr)
    sys.stdout.write(xml)
    return 0
