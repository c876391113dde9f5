import sys, time
from pathlib import Path
from safetaxi.campaign.run import cases, run_campaign, Progress
from safetaxi.campaign.report import write_report, markdown
from safetaxi.campaign.families import FAMILIES
fams = sys.argv[1].split(",") if sys.argv[1] != "all" else list(FAMILIES)
n = int(sys.argv[2]); out = Path(sys.argv[3])
todo = cases(fams, n, ["safetaxi", "wait-and-go"])
t0 = time.monotonic()
rows = run_campaign(todo, out, workers=2, on_result=Progress(len(todo)))
s = write_report(rows, out, time.monotonic() - t0)
print(markdown(s))
