from services.analysis.service import main

main()
