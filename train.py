"""Train tabular Q-learning on batched MJX environments (``mjxpend.traincli``).

python train.py --robot model2 --num-envs 256
"""

import signal
import sys


def _stop(signum: int, frame: object) -> None:
    # Until training installs its own handler (mjxpend.signals.StopFlag) there is nothing to
    # save: leave with the interrupted code, not a traceback from inside an import.
    raise SystemExit(130)


signal.signal(signal.SIGINT, _stop)
signal.signal(signal.SIGTERM, _stop)

from mjxpend.traincli import main  # noqa: E402  (after the handlers: JAX imports for seconds)

if __name__ == "__main__":
    sys.exit(main())
