"""``python -m granular_sound.cli``: the same as the ``granular-sound`` command."""

from granular_sound.cli.main import main

raise SystemExit(main())
