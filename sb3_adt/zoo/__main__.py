import sys

from sb3_adt.zoo.launcher import main

if __name__ == "__main__":
    sys.exit(main())
