#!/usr/bin/env bash
# Regenerate the reports of every certificate in certificates/ into reports/ (HTML and PDF,
# plus reports/index.html).  Closed-loop run files (lpvcert.run/1) in certificates/ or runs/
# are attached to the certificate whose sha256 they record.
#
#   bash reports/make_reports.sh                  # both formats
#   bash reports/make_reports.sh --formats html   # options of python -m lpvcert.report.examples
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 -m lpvcert.report.examples --certificates certificates --reports reports "$@"
