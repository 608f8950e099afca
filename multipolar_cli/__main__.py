from multipolar_cli.cli import main

main()
