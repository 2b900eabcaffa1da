from fastmvs_cli.cli import main

main()
