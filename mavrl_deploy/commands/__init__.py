"""One module per `mavrl` subcommand: each defines `add_parser(subparsers)` and keeps heavy
imports inside its handler, so `mavrl --help` is instant and the flight path never loads torch."""
