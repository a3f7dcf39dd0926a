from vpil_cli.main import main

main()
