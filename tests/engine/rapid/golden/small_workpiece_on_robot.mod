MODULE TRIM_GOLDEN1
  ! golden test program
  ! job GOLDEN1, order O-1, created 2026-01-01T00:00:00Z
  PERS tooldata tSpindle:=[FALSE,[[750.000,0.000,1000.000],[0.000000,0.000000,
    1.000000,0.000000]],[0.5,[0.000,0.000,40.000],[1.000000,0.000000,0.000000,
    0.000000],0,0,0]];
  PERS wobjdata wModel:=[TRUE,TRUE,"",[[0.000,0.000,60.000],[1.000000,0.000000,
    0.000000,0.000000]],[[0.000,0.000,0.000],[1.000000,0.000000,0.000000,
    0.000000]]];
  LOCAL CONST speeddata vTrim:=[22,500,5000,1000];
  LOCAL CONST speeddata vPlunge:=[10,500,5000,1000];
  LOCAL CONST speeddata vAir:=[100,500,5000,1000];
  LOCAL CONST zonedata zTrim:=[FALSE,0.3,0.3,0.3,0.03,0.3,0.03];
  PROC main()
    ConfL \On;
    MoveAbsJ [[-0.1702,1.1425,7.9828,0,-99.1252,130.1702],[9E9,9E9,9E9,9E9,9E9,
      9E9]],vAir,fine,tSpindle\WObj:=wModel;
    MoveL [[2.915,0.000,8.750],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,1],
      [9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,1;
    WaitTime 2;
    MoveL [[2.915,0.000,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vPlunge,fine,tSpindle\WObj:=wModel;
    MoveL [[2.746,0.970,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.265,1.829,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.085,2.699,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,0,1,1],
      [9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-0.369,2.883,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-1.728,2.336,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.647,1.197,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.895,-0.246,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-2.407,-1.627,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[-1.308,-2.595,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[0.124,-2.905,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.526,-2.477,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.542,-1.420,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.915,0.000,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.746,0.970,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[2.265,1.829,-1.250],[0.000000,0.906308,0.422618,0.000000],[-1,0,1,
      1],[9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\WObj:=wModel;
    MoveL [[1.085,2.699,-1.250],[0.000000,0.906308,0.422618,0.000000],[0,0,1,1],
      [9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,fine,tSpindle\WObj:=wModel;
    MoveL [[1.085,2.699,8.750],[0.000000,0.906308,0.422618,0.000000],[0,0,1,1],
      [9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,0;
  ENDPROC
ENDMODULE
