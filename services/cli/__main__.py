"""`python -m services.cli ...`: what the launcher and the tests run as `spf`."""
from . import main

main()
