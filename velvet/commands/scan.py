def register(subparsers, parents):
    pass
