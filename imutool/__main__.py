from imutool.cli import main

main()
