"""RPLidar A1: wire protocol parser, revolution assembly, pyserial driver."""
