# the verified evaluation of the real Ouster drive alone (map = first half; no revisits: the unknown check)
import json
import logging
from pathlib import Path

from model.encoder import Encoder, default_workers
from training import revisit, verified_eval

logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
src = Path("../shared/data/real/ouster-riverside")
out = Path("eval/revisit-real")
res = verified_eval.evaluate_verified(revisit.load_scans(src), Encoder.from_pretrained(workers=default_workers()),
      settings=["none", "yaw:180", "so3"], k=10, radius=5.0, max_queries=40, calibration_queries=40)
res.update(source=str(src), profile="ouster-riverside")
full = {"datasets": {"ouster-riverside": res}}
(out / "verified-ouster.json").write_text(json.dumps(full, indent=1, sort_keys=True) + "\n")
(out / "verified-ouster.md").write_text(verified_eval.markdown(full))
print(verified_eval.markdown(full))
