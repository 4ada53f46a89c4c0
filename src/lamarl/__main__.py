from lamarl.cli import main

main()
