"""`python -m dome.daemon`: domed."""
from .main import main

raise SystemExit(main())
