# the verified evaluation of the seed-11 small town with the unthinned run00 map (hdl64e)
import json
import logging
from pathlib import Path

from datasets.layout import read_dataset_json
from model.encoder import Encoder, default_workers
from training import revisit, verified_eval

logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
src = Path("/tmp/revisit/small11")  # rpr-data synth --size small --seed 11 --scan-spacing 2 --sensor hdl64e,vlp16,os1-128,livox
out = Path("eval/revisit-small-seed11")
scans = [s for s in revisit.load_scans(src) if s.profile == "hdl64e"]
res = verified_eval.evaluate_verified(scans, Encoder.from_pretrained(workers=default_workers()),
      settings=["none", "yaw:180", "so3"], regions=read_dataset_json(src)["test_regions"], k=10, radius=5.0,
      max_queries=60, calibration_queries=60, progress=False)
res.update(source=str(src), profile="hdl64e")
full = {"datasets": {"small11 (full run00 map)": res}}
(out / "verified-full-map.json").write_text(json.dumps(full, indent=1, sort_keys=True) + "\n")
(out / "verified-full-map.md").write_text(verified_eval.markdown(full))
verified_eval.plot_pr(full, out / "verified-full-map-pr.png")
print(verified_eval.markdown(full))
