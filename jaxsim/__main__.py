"""``python -m jaxsim COMMAND ...``: the same as the ``jaxsim`` command."""

from .cli import main

raise SystemExit(main())
