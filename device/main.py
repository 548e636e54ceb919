"""Board entry point: run the firmware forever, unless the last reboot asked for the REPL (to reflash)."""

import hw

if hw.take_repl_flag():
    print("assistloc: REPL boot requested; firmware not started")
else:
    from firmware import Firmware

    Firmware().run()
