"""index.browse: keyset pages over the metadata, bounding boxes, cursors."""

from __future__ import annotations

import pytest

from index.browse import BBox, MapBrowser, decode_cursor, encode_cursor
from index.errors import IndexCorruptError
from index.metadata import METADATA_FILE, write_metadata
from index.records import SubmapRecord


def _records(ids):
    return [SubmapRecord(i, f"s{i}.bin", "a" if i % 3 else "b", i, float(i % 10), float(i // 10), 0.0,
                         None, None, None, None, None) for i in ids]


@pytest.fixture
def browser(tmp_path):
    ids = [i for i in range(100) if i % 7]  # gaps in the ids, as after `rpr-index remove`
    write_metadata(tmp_path / METADATA_FILE, _records(ids))
    b = MapBrowser(tmp_path)
    yield b, ids
    b.close()


def test_pages_follow_the_ids_across_gaps(browser):
    b, ids = browser
    seen, cursor = [], None
    while True:
        page = b.page(columns=("id", "x"), limit=13, cursor=cursor)
        assert len(page.rows) <= 13 and all(len(row) == 2 for row in page.rows)
        seen += [row[0] for row in page.rows]
        cursor = page.next_cursor
        if cursor is None:
            break
    assert seen == ids


def test_a_filtered_page_holds_only_matching_rows_and_includes_the_bounds(browser):
    b, ids = browser
    records, cursor = b.records(bbox=BBox(2, 3, 4, 5), run="a", limit=1000)
    expected = [r.id for r in _records(ids) if 2 <= r.x <= 4 and 3 <= r.y <= 5 and r.run == "a"]
    assert [r.id for r in records] == expected and cursor is None and expected
    assert b.runs() == ["a", "b"]


def test_cursors_round_trip_and_strangers_are_refused():
    assert decode_cursor(encode_cursor(12345)) == 12345
    for bad in ("", "x", encode_cursor(3)[:-2] + "!!", "YmVmb3JlOjM"):  # the last: "before:3"
        with pytest.raises(ValueError, match="next_cursor of an earlier page"):
            decode_cursor(bad)


@pytest.mark.parametrize("text, message", [
    ("1,2,3", "four numbers"), ("1,2,3,x", "four numbers"), ("1,2,inf,4", "finite"),
    ("5,0,1,1", "minx <= maxx"), ("0,5,1,1", "miny <= maxy")])
def test_bad_boxes_say_what_was_expected(text, message):
    with pytest.raises(ValueError, match=message):
        BBox.parse(text)
    assert BBox.parse(" -1.5, 2,3 ,4") == BBox(-1.5, 2.0, 3.0, 4.0)


def test_bad_limits_columns_and_files(browser, tmp_path):
    b, _ = browser
    with pytest.raises(ValueError, match="limit"):
        b.page(limit=0)
    with pytest.raises(ValueError, match="unknown metadata columns"):
        b.page(columns=("id", "secret"))
    with pytest.raises(IndexCorruptError, match="missing"):
        MapBrowser(tmp_path / "nowhere")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / METADATA_FILE).write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(IndexCorruptError, match="not a readable metadata database"):
        MapBrowser(tmp_path / "bad")
