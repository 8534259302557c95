MODULE TRIM_X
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
    Load \Dynamic,"HOME:/trim/TRIM_X_P01.mod";
    Load \Dynamic,"HOME:/trim/TRIM_X_P02.mod";
    ConfL \On;
    MoveAbsJ [[-0.1142,1.2294,7.8943,-180,99.1238,-29.8858],[9E9,9E9,9E9,9E9,
      9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    MoveL [[3.001,0.000,8.750],[0.000000,0.965926,0.258819,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,1;
    WaitTime 2;
    MoveL [[3.001,0.000,-1.250],[0.000000,0.965926,0.258819,0.000000],[-1,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vPlunge,fine,tSpindle\WObj:=wModel;
    %"TRIM_X_R01"%;
    %"TRIM_X_R02"%;
    MoveL [[1.205,2.748,8.750],[0.000000,0.965926,0.258819,0.000000],[0,-2,-1,
      0],[9E9,9E9,9E9,9E9,9E9,9E9]],vAir,fine,tSpindle\WObj:=wModel;
    SetDO doSpindleOn,0;
    UnLoad "HOME:/trim/TRIM_X_P01.mod";
    UnLoad "HOME:/trim/TRIM_X_P02.mod";
  ENDPROC
ENDMODULE
